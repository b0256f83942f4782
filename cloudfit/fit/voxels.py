"""Voxel-by-voxel refinement of a cloud's density against one or several views (tomography).

The metaball fitter describes a cloud by a few balls; it cannot represent what the balls cannot
(rel. 3-D error ~60 % with 5 views). ``refine_voxels`` frees one parameter per voxel of a coarse grid
(typically the fitted metaballs voxelised at 24-32 voxels along the longest axis, with a margin) and
fits it to the same images, the AT3D way; optics (g, albedo, extinction_scale), sun, sky and
exposure stay those of the scene (the metaball fit's values).

Parameters and objective (``x`` (nx, ny, nz), ``rho = softplus(x)`` the density, dimensionless;
softplus(x) ~ e^x for x << 0, so ``x`` is a log-density near zero and the density itself above ~1;
rho >= 0 and the gradients stay finite at rho -> 0):

    L(x) = sum_views sum_px w (f - t)^2 / sum_px w t^2                      (losses.LossFunction l2)
           + smooth_weight * mean_{neighbour pairs} (x_i - x_j)^2            (smoothness prior)
           + carve_weight * mean_{carved voxels} rho^2                      (space carving)

A voxel is *carved* when some view sees its centre (inside that image, in front of the camera) on
a pixel outside that view's cloud mask dilated by ``carve_dilate_px``: clear sky along a ray means
no cloud anywhere on it. Carved voxels also start at the density ``floor_carved``, the others at
max(init, ``floor``). Optimiser: Adam (the default: on the same-model test, 30 renders per view,
3-D error 61 % -> 19-21 %) or torch L-BFGS with strong Wolfe line search (-> 47-51 %, although it
fits the images 5x better: it hardly moves the voxels of small density).

``grid_volume_error`` is ``views.density_volume_error`` for a voxel grid: the same relative RMSE
and bias of extinction x density, on one grid around both clouds (trilinear resampling).

Measured on the Mitsuba tomography set (experiments/fit_tomography.py voxels; docs/data/
fit_tomography.csv): the refinement makes the 3-D error *worse* than its metaball start on every
cloud and subset (seed 0, 5 views: 60 % -> 71 %, bias +6 % -> +32 %), with any optimiser and
smoothness tried, because the images do not pin the density down: the targets' Monte Carlo noise
(~20 % of the image norm per view) plus the model's error against Mitsuba (discrete ordinates n = 2)
leave the truth's own image loss no lower than the metaballs' (0.53 vs 0.54), and the fit lowers
the loss well below the truth's by piling density into the cloud's interior (2-3 voxels deep,
x2-3), which a cloud of optical thickness ~15 hides from every view. Carving is not the problem: no
true cloud is carved and carved voxels stay empty. On the same clouds thinned to a largest optical
thickness of 17 (fit_tomography.py render_thin), started from five-view metaball fits at 40 / 34 %,
it reaches 28 / 32 % within 5 evaluations and then 38 / 58 % at 40, fitting noise and model error;
``noise_loss`` (the discrepancy principle) stops it only at evaluation 34 (n = 4) or never (n = 2).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import torch
import torch.nn.functional as F

from forward.grid import DensityGrid, GridSpec, Shape3, Vec3, sample_grid


@dataclass
class VoxelResult:
    """What ``refine_voxels`` returns.

    density: the fitted density grid (dimensionless, detached; extinction = extinction_scale x it).
    history: per objective evaluation, dict(evaluation, loss, image_loss, time_s).
    image_loss: final sum over views of the normalised l2 image loss; view_losses: per view.
    carved: (nx, ny, nz) bool, the voxels seen as clear sky by some view.
    time_s: wall time (s) of the refinement; info: settings and counts.
    """

    density: DensityGrid
    history: list
    image_loss: float
    view_losses: list
    carved: torch.Tensor
    time_s: float
    info: dict = field(default_factory=dict)

    @property
    def loss_history(self) -> list:
        """The total loss per evaluation."""
        return [h["loss"] for h in self.history]


def softplus_inv(y: torch.Tensor) -> torch.Tensor:
    """x with softplus(x) = y (y > 0), stable for small and large y."""
    return torch.where(y > 20.0, y, torch.log(torch.expm1(y.clamp_min(1e-30))))


def voxel_init(balls, resolution: int = 28, margin_voxels: float = 3.0, dtype=torch.float32,
               device=None) -> DensityGrid:
    """Metaballs (centres (B, 3) km, radii (B,) km, densities (B,)) voxelised on cubic voxels:
    ``resolution`` voxels along the longest axis, ``margin_voxels`` of them empty on each side (room
    for the refinement to grow the cloud)."""
    from forward.metaballs import grid_spec_for_metaballs, voxelize_metaballs

    c, r, d = (torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=torch.float64) for x in balls)
    c, r, d = c.reshape(-1, 3), r.reshape(-1), d.reshape(-1)
    spec = grid_spec_for_metaballs(c, r, int(resolution), float(margin_voxels))
    with torch.no_grad():
        v = voxelize_metaballs(c, r, d, spec)
    return DensityGrid(v.to(dtype=dtype, device=device), spec)


def _camera(section, dtype, device):
    from forward.camera import PinholeCamera

    def t(x):
        return torch.tensor(x, dtype=dtype, device=device)

    return PinholeCamera(t(section.position), t(section.look_at), t(section.up), section.fov_deg, section.width,
                         section.height)


def _voxels_in_view(spec: GridSpec, cam):
    """(inside (nx, ny, nz) bool, iy, ix long): the voxel centres in front of the camera and inside its
    image, and the pixel each projects onto."""
    pts = spec.voxel_centres(dtype=torch.float64)
    cam64 = dataclasses.replace(cam, position=cam.position.detach().cpu().double(),
                                look_at=cam.look_at.detach().cpu().double(), up=cam.up.detach().cpu().double())
    xy = cam64.project(pts)
    _, _, fwd = cam64.basis()
    front = ((pts - cam64.position) * fwd).sum(-1) > 0
    ix, iy = torch.floor(xy[..., 0]).long(), torch.floor(xy[..., 1]).long()
    inside = front & (ix >= 0) & (ix < cam.width) & (iy >= 0) & (iy < cam.height)
    return inside, iy, ix


def _seen_on_sky(spec: GridSpec, cam, sky_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(seen, on sky): the voxels inside the camera's image, and those of them on a ``sky_mask`` pixel."""
    inside, iy, ix = _voxels_in_view(spec, cam)
    sky = torch.zeros(spec.shape, dtype=torch.bool)
    sky[inside] = sky_mask[iy[inside], ix[inside]]
    return inside, sky


def carve_mask(spec: GridSpec, cameras: list, clouds: list, dilate_px: int = 1) -> torch.Tensor:
    """(nx, ny, nz) bool: voxel centres that some camera sees (in front of it, inside its image) on
    a pixel outside its cloud mask (``clouds[i]`` (H, W) bool) dilated by ``dilate_px`` pixels."""
    from scipy import ndimage

    carved = torch.zeros(spec.shape, dtype=torch.bool)
    for cam, cloud in zip(cameras, clouds, strict=True):
        m = np.asarray(cloud, bool)
        if dilate_px > 0:
            m = ndimage.binary_dilation(m, iterations=int(dilate_px))
        carved |= _seen_on_sky(spec, cam, ~torch.as_tensor(m))[1]
    return carved


def cloud_hull(spec: GridSpec, cameras: list, clouds: list) -> torch.Tensor:
    """(nx, ny, nz) bool: the voxel centres that at least one camera sees inside its image and every
    camera that sees them sees on a cloud pixel (``clouds[i]`` (H, W) bool): the visual hull of the
    views' cloud masks, clipped to the grid (one view's is the cloud pixels' cone through the box)."""
    seen = torch.zeros(spec.shape, dtype=torch.bool)
    on_sky = torch.zeros(spec.shape, dtype=torch.bool)
    for cam, cloud in zip(cameras, clouds, strict=True):
        s, k = _seen_on_sky(spec, cam, ~torch.as_tensor(cloud, dtype=torch.bool).cpu())
        seen |= s
        on_sky |= k
    return seen & ~on_sky


def noise_image_loss(targets: list, noise_images: list) -> float:
    """The summed normalised l2 image loss (as ``VoxelObjective``'s) of each target plus its noise
    image (H, W, 3): what a perfect model scores against these targets, the discrepancy principle's
    level for ``refine_voxels(noise_loss=...)``. For two independent renders a and b whose mean is the
    target, the noise image is (a - b) / 2."""
    from cloudfit.fit.losses import LevelData, LossFunction

    total = 0.0
    for tg, noise in zip(targets, noise_images, strict=True):
        img = torch.as_tensor(tg.image, dtype=torch.float64)
        data = LevelData(img, torch.as_tensor(tg.weight, dtype=torch.float64), torch.as_tensor(tg.cloud), 0)
        total += float(LossFunction({"l2": 1.0}, data).total(img + torch.as_tensor(noise, dtype=torch.float64)))
    return total


def smoothness(x: torch.Tensor) -> torch.Tensor:
    """Mean over the 3 (n-1) n^2 neighbour pairs of the squared difference of ``x`` (nx, ny, nz)."""
    d = [torch.diff(x, dim=a) for a in range(3)]
    total = torch.stack([(v * v).sum() for v in d]).sum()
    return total / max(sum(v.numel() for v in d), 1)


class VoxelObjective:
    """The views' image losses for densities on one grid: each target's camera, the scene's medium,
    sun and sky, the ``[render]`` settings with ``ms_method`` / ``sky_elements`` / ``ordinates_n``,
    and the normalised l2 loss (``losses.LossFunction``) on each target's weighted pixels."""

    def __init__(self, targets: list, scene_cfg, spec: GridSpec, *, ms_method: str = "diffusion",
                 sky_elements: int = 6, ordinates_n: int = 2, exposure_stops: float = 0.0,
                 dtype: torch.dtype = torch.float32, device=None):
        from cloudfit.fit.losses import LevelData, LossFunction
        from cloudfit.scene import build_scene
        from forward.lights import ConstantSky

        self.spec, self.device, self.dtype = spec, torch.device(device or "cpu"), dtype
        self.scene = st = build_scene(scene_cfg, device=self.device, dtype=dtype)
        black = isinstance(st.sky, ConstantSky) and float(st.sky.radiance.abs().max()) == 0.0 and (
            st.sky.ground_radiance is None or float(st.sky.ground_radiance.abs().max()) == 0.0)
        self.settings = dataclasses.replace(st.settings, multiple_scattering=ms_method,
                                            sky_elements=0 if black else int(sky_elements), ordinates_n=int(ordinates_n))
        self.gain = 2.0 ** float(exposure_stops)
        self.cameras, self.losses, self.clouds = [], [], []
        for k, tg in enumerate(targets):
            if tg.kind != "render" or tg.scene_cfg is None:
                raise ValueError(f"target {k} is not a render with a known camera")
            cam = _camera(tg.scene_cfg.camera, dtype, self.device)
            if (cam.width, cam.height) != (tg.width, tg.height):
                raise ValueError(f"target {k} is {tg.width}x{tg.height}, its camera {cam.width}x{cam.height}")
            self.cameras.append(cam)
            self.clouds.append(tg.cloud)
            data = LevelData(torch.as_tensor(tg.image, dtype=dtype, device=self.device),
                             torch.as_tensor(tg.weight, dtype=dtype, device=self.device),
                             torch.as_tensor(tg.cloud, device=self.device), 0)
            self.losses.append(LossFunction({"l2": 1.0}, data))

    def view_losses(self, rho: torch.Tensor) -> list:
        """Per view, the scalar loss of the density ``rho`` (nx, ny, nz) (differentiable)."""
        from forward.render import render

        st, grid = self.scene, DensityGrid(rho, self.spec)
        return [lf.total(self.gain * render(grid, st.medium, st.sun, st.sky, cam, self.settings).radiance)
                for cam, lf in zip(self.cameras, self.losses, strict=True)]


def image_losses(targets: list, scene_cfg, density: DensityGrid, **kw) -> list:
    """Per view, the normalised l2 image loss of ``density`` (``VoxelObjective`` keywords)."""
    obj = VoxelObjective(targets, scene_cfg, density.spec, device=density.values.device, **kw)
    with torch.no_grad():
        return [float(v) for v in obj.view_losses(density.values.to(obj.dtype))]


def refine_voxels(targets: list, scene_cfg, init_density: DensityGrid, *, iters: int = 30,
                  ms_method: str = "diffusion", sky_elements: int = 6, ordinates_n: int = 2,
                  smooth_weight: float = 1e-3, carve_weight: float = 1e-2, carve_dilate_px: int = 1,
                  floor: float = 1e-2, floor_carved: float = 1e-4, optimizer: str = "adam", lr: float = 0.2,
                  exposure_stops: float = 0.0, history_size: int = 20, time_limit_s: float | None = None,
                  dtype: torch.dtype = torch.float32, device=None, progress=None,
                  noise_loss: float | None = None) -> VoxelResult:
    """Fit one density per voxel of ``init_density``'s grid to the target images.

    Args:
        targets: render ``Target``s (``targets.load_target`` / ``views.load_views``), each with its
            ``scene_cfg`` giving its camera; images (H, W, 3) linear radiance.
        scene_cfg: ``SceneConfig`` giving medium (g, albedo, extinction_scale 1/km, phase), sun, sky
            and ``[render]`` settings (e.g. the metaball fit's fitted_scene.toml); its density is unused.
        init_density: the starting grid (nx, ny, nz), dimensionless, on its box (km); its shape and
            box are those of the result.
        iters: optimiser iterations (Adam: one evaluation each; L-BFGS: at most 1.25 x iters).
        ms_method: ``[render] multiple_scattering`` of the model ("diffusion", "discrete_ordinates", ...).
        sky_elements: sky light on the cloud (0 = off; 0 anyway under a black constant sky).
        ordinates_n: angular resolution of "discrete_ordinates".
        smooth_weight: weight of the smoothness prior (mean squared neighbour difference of x; the
            image term starts at ~0.01-1 per view; on the same-model test 1e-4..1e-3 changed the
            3-D error by < 1 % point, 1e-2 raised it from 26 % to 38 %).
        carve_weight: weight of the pull to zero of the carved voxels (mean of rho^2 over them).
        carve_dilate_px: cloud masks are dilated by this many pixels before carving.
        floor, floor_carved: starting density of the uncarved / carved voxels at least.
        optimizer: "adam" (step ``lr`` in x, cosine decay to lr / 10; the default: on the
            same-model test it ended at 19-21 % 3-D error where L-BFGS, fitting the images 5x
            better, ended at 47-51 %: L-BFGS moves the voxels of small density, whose gradient
            softplus' damps, hardly at all) or "lbfgs" (strong Wolfe line search).
        exposure_stops: the cloud light and the sky are multiplied by 2^exposure_stops.
        time_limit_s: stop after this wall time (checked every 10 L-BFGS iterations / every step).
        dtype, device: of the renders (default: init_density's device).
        progress: optional callable(entry: dict, density (nx, ny, nz) tensor) after each evaluation.
        noise_loss: the image loss that the targets' noise alone gives (summed over the views, e.g.
            from two independent renders: ``noise_image_loss``): the discrepancy principle stops at
            the first evaluation whose image loss falls to it and returns that iterate (below it the
            voxels fit the noise: on the thinned five-view Mitsuba cloud the 3-D error rose from 28 %
            to 38 % while the image loss fell past the truth's own). None = run ``iters``.
    """
    device = torch.device(device) if device is not None else init_density.values.device
    spec = init_density.spec
    obj = VoxelObjective(targets, scene_cfg, spec, ms_method=ms_method, sky_elements=sky_elements,
                         ordinates_n=ordinates_n, exposure_stops=exposure_stops, dtype=dtype, device=device)
    carved = carve_mask(spec, obj.cameras, obj.clouds, carve_dilate_px).to(device)
    n_carved = max(int(carved.sum()), 1)

    v0 = init_density.values.detach().to(device=device, dtype=torch.float64)
    v0 = torch.where(carved, torch.full_like(v0, floor_carved), v0.clamp_min(floor))
    x = softplus_inv(v0).to(dtype).requires_grad_(True)
    history: list = []
    best: dict[str, Any] = dict(loss=math.inf, x=x.detach().clone(), views=[])
    t0 = time.perf_counter()

    def objective(xx: torch.Tensor):
        rho = F.softplus(xx)
        view_losses = obj.view_losses(rho)
        image = sum(view_losses)
        total = image + smooth_weight * smoothness(xx) + carve_weight * (rho[carved] ** 2).sum() / n_carved
        return total, image, [float(v.detach()) for v in view_losses]

    last: dict = {}
    stopped: dict = {}

    def closure():
        # L-BFGS re-evaluates the point it stopped at when stepped again: reuse that evaluation
        if last and torch.equal(last["x"], x.detach()):
            x.grad = last["grad"].clone()
            return last["total"]
        opt.zero_grad()
        total, image, views = objective(x)
        total.backward()
        assert x.grad is not None
        last.update(x=x.detach().clone(), grad=x.grad.detach().clone(), total=total.detach())
        h = dict(evaluation=len(history) + 1, loss=float(total.detach()), image_loss=float(image.detach()),
                 time_s=time.perf_counter() - t0)
        history.append(h)
        if progress is not None:
            progress(h, F.softplus(x.detach()))
        if stopped:  # an L-BFGS line search may evaluate again after the stop: the stop's iterate stays
            return total
        if (math.isfinite(h["loss"]) and h["loss"] < best["loss"]) or (
                noise_loss is not None and h["image_loss"] <= noise_loss):
            best.update(loss=h["loss"], x=x.detach().clone(), views=views, image=h["image_loss"])
        if noise_loss is not None and h["image_loss"] <= noise_loss:  # the discrepancy principle
            stopped.update(evaluation=h["evaluation"], image_loss=h["image_loss"], noise_loss=float(noise_loss))
        return total

    def out_of_time() -> bool:
        return time_limit_s is not None and time.perf_counter() - t0 > time_limit_s

    if optimizer == "lbfgs":
        chunk = 10
        opt: torch.optim.Optimizer = torch.optim.LBFGS(
            [x], lr=1.0, max_iter=chunk, max_eval=int(1.25 * chunk), history_size=history_size,
            line_search_fn="strong_wolfe", tolerance_grad=1e-10, tolerance_change=1e-12)
        done = 0
        while done < iters and not out_of_time() and not stopped:
            opt.param_groups[0]["max_iter"] = min(chunk, iters - done)
            n_before = opt.state[x].get("n_iter", 0)
            opt.step(closure)
            n_after = opt.state[x].get("n_iter", 0)
            if n_after == n_before:  # converged (gradient or change below tolerance)
                break
            done += n_after - n_before
    elif optimizer == "adam":
        opt = torch.optim.Adam([x], lr=lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(iters, 1), eta_min=lr / 10)
        for _ in range(iters):
            if out_of_time() or stopped:
                break
            opt.step(closure)
            sched.step()
    else:
        raise ValueError(f"optimizer must be 'lbfgs' or 'adam', got {optimizer!r}")
    seconds = time.perf_counter() - t0
    rho = F.softplus(best["x"]).detach()
    info = dict(optimizer=optimizer, iters=iters, evaluations=len(history), ms_method=ms_method,
                sky_elements=obj.settings.sky_elements, smooth_weight=smooth_weight, carve_weight=carve_weight,
                carved_voxels=int(carved.sum()), voxels=spec.num_voxels, shape=list(spec.shape),
                initial_loss=history[0]["loss"] if history else float("nan"),
                initial_image_loss=history[0]["image_loss"] if history else float("nan"),
                stopped_by="noise_loss" if stopped else "iters", discrepancy=dict(stopped) or None)
    return VoxelResult(DensityGrid(rho, spec), history, float(best.get("image", math.nan)), best["views"],
                       carved.cpu(), seconds, info)


def grid_volume_error(fitted: DensityGrid, true, extinction_fit: float, extinction_true: float,
                      resolution: int = 64) -> dict:
    """``views.density_volume_error`` for a fitted voxel grid.

    Args:
        fitted: the fitted density grid (dimensionless).
        true: the truth, a ``DensityGrid`` or metaballs (centres (B, 3) km, radii (B,) km, densities (B,)).
        extinction_fit, extinction_true: extinction_scale (1/km) of each; compared: extinction x density.
        resolution: cubic voxels along the longest axis of the box holding both clouds.

    Returns dict(rel_rmse = ||b_fit - b_true|| / ||b_true|| over the voxels where either is non-zero,
    bias = sum(b_fit - b_true) / sum(b_true), voxels, resolution); b_fit is the fitted grid
    resampled trilinearly at the comparison grid's voxel centres (0 outside its box)."""
    from forward.metaballs import metaball_bounds, voxelize_metaballs

    if isinstance(true, DensityGrid):
        lo_t, hi_t = list(true.spec.lower), list(true.spec.upper)
    else:
        ct, rt, dt = (torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=torch.float64) for a in true)
        ct, rt, dt = ct.reshape(-1, 3), rt.reshape(-1), dt.reshape(-1)
        lo_t, hi_t = metaball_bounds(ct, rt)
    lo = [min(a, b) for a, b in zip(fitted.spec.lower, lo_t, strict=True)]
    hi = [max(a, b) for a, b in zip(fitted.spec.upper, hi_t, strict=True)]
    h = max(b - a for a, b in zip(lo, hi, strict=True)) / int(resolution)
    shape = tuple(max(int(math.ceil((b - a) / h)), 1) for a, b in zip(lo, hi, strict=True))
    mid = [(a + b) / 2 for a, b in zip(lo, hi, strict=True)]
    lower = cast(Vec3, tuple(m - n * h / 2 for m, n in zip(mid, shape, strict=True)))
    upper = cast(Vec3, tuple(m + n * h / 2 for m, n in zip(mid, shape, strict=True)))
    spec = GridSpec(lower, upper, cast(Shape3, shape))
    pts = spec.voxel_centres(dtype=torch.float64)
    with torch.no_grad():
        bf = float(extinction_fit) * sample_grid(fitted.values.detach().cpu().double(), fitted.spec, pts)
        if isinstance(true, DensityGrid):
            bt = float(extinction_true) * sample_grid(true.values.detach().cpu().double(), true.spec, pts)
        else:
            bt = float(extinction_true) * voxelize_metaballs(ct, rt, dt, spec)
    from cloudfit.fit.views import field_error

    return field_error(bf, bt, resolution)
