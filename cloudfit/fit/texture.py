"""The voxel texture round: a photo's fine detail drawn into the fitted cloud's density, voxel by voxel.

A metaball fit draws a cloud no finer than its balls and its grid: on the shared cumulus photos the
fits are about as sharp as the photo blurred by 2-3 px, and most of their remaining cloud RMSE is
texture finer than 3 px (``experiments/photo_texture_floor.py``, docs/fitting.md "Photos"). After the
fit (and its uncertainties, which stay the metaball model's), this round frees one density per voxel
of the grid the fit renders (the model's resolution and margin) and fits the same image loss:

    rho = softplus(x),   x0 = softplus^-1(max(rho_metaballs, 1e-3)) inside the balls' support and the views'
                         cloud hull (seen by some view, on cloud pixels in every view that sees them),
                         softplus^-1(1e-6) elsewhere (seen on sky by some view, or by none)
    L(x) = sum_views loss_view(image(rho)) + texture_smooth x mean_{neighbour pairs} (x_i - x_j)^2

with Adam (step ``texture_lr`` in x), ``texture_iters`` iterations or ``texture_time_limit_s``; the
iterate with the lowest image loss is the result. Optics, sun, sky, exposure and white balance stay
the fit's. Rays march the whole grid box (not the balls' hull); the voxels that a view sees on sky
pixels (or that no view sees) start nearly empty (1e-6) and grow only slowly, so no haze spreads over
the sky.

What it is not: from one view, density along a pixel's ray is not determined (the texture goes
where the gradient puts it, mostly the first optical depths seen), so ``fitted_density.npz`` is an
image-matching refinement, not a 3-D retrieval; the reported g, albedo, optical thickness and their
sigmas are the metaball fit's. Its gain is in-sample: with random 4 px blocks of a photo held out of
the loss (``experiments/photo_texture_holdout.py``, 100 iterations, this start), the held-out blocks
got worse on N091 (metaballs 7.0 -> 11.1 % cloud RMSE) and a little better on N083 (13.2 -> 12.3 %)
while the fitted ones improved to 3.9 / 4.7 % (docs/data/photo_texture_start.csv; those runs' start
also saw the held-out blocks' cloud mask, which can only have helped them). Checkpointed every
``checkpoint_every`` iterations into ``texture_checkpoint.pt`` beside the fit's own checkpoint; a
resumed round continues bit-identically.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F

from cloudfit.fit.params import softplus_inv
from cloudfit.fit.voxels import cloud_hull, smoothness
from forward.grid import DensityGrid

TEXTURE_CHECKPOINT = "texture_checkpoint.pt"
#: starting density of the voxels inside some ball's support whose metaball density is lower, and of
#: the voxels of the views' cloud hull outside the balls
FLOOR_DENSITY = 1e-3
#: starting density of the voxels outside the balls' support and the views' cloud hull (seen on sky by
#: some view, or by none): a haze of optical depth 1.5e-4 across
#: a photo fit's box (extinction 30 / km, boxes about 5 km on the shared photos), where FLOOR_DENSITY gave the
#: first photo run a visible haze over the sky (N017: alpha 0.9 % median on its sky pixels); Adam's
#: steps are scale-free (about texture_lr in x, i.e. in log density, per step), so these voxels can
#: grow where the image asks for cloud, but slowly: 40 steps take them to about 5e-5
FLOOR_OUTSIDE = 1e-6


@dataclass
class TextureResult:
    """What ``texture_round`` returns.

    density: the textured grid (dimensionless, detached). images: per view, (image (H, W, 3),
    alpha (H, W)) numpy float64 of it. history: per iteration, dict(iteration, image_loss, loss,
    time_s). info: settings, counts, the image loss before and after, why it stopped.
    """

    density: DensityGrid
    images: list
    history: list
    info: dict = field(default_factory=dict)


def start_density(views: list, grid0: DensityGrid) -> torch.Tensor:
    """The round's starting density (nx, ny, nz) float64: the metaballs' where it is at least
    FLOOR_DENSITY, FLOOR_DENSITY elsewhere in the balls' support and in the views' cloud hull
    (``voxels.cloud_hull``: seen by some view, and on cloud pixels in every view that sees them, so that
    a cloud the balls missed, a flat base below them, can grow at Adam's pace from there), FLOOR_OUTSIDE
    elsewhere (a view sees the voxel on sky, or none sees it)."""
    v0 = grid0.values.detach().double().cpu()
    cams = [model.camera_for(data.width, data.height) for model, data, _ in views]
    hull = cloud_hull(grid0.spec, cams, [data.cloud for _, data, _ in views])
    floor = torch.where(hull, torch.full_like(v0, FLOOR_DENSITY), torch.full_like(v0, FLOOR_OUTSIDE))
    return torch.where(v0 > 0, v0.clamp_min(FLOOR_DENSITY), floor).to(grid0.values.device)


def texture_round(views: list, state, options, *, outdir: str | Path | None = None, fingerprint: str = "",
                  resume: bool = False, stop_after: int | None = None) -> TextureResult:
    """Fit one density per voxel to the views' images, starting from the state's metaballs.

    Args:
        views: [(SceneModel, LevelData at full size, LossFunction)] of the fit (view 0 first); the
            grid is view 0's model's (``SceneModel.density_grid``).
        state: the fitted ``CloudState`` (optics, sun, exposure as fitted; its balls are the start).
        options: ``FitOptions`` (texture_iters for the kind of view 0's target is the caller's choice:
            ``texture_iters`` here is taken as given, None meaning 0).
        outdir, fingerprint, resume: the checkpoint's folder, the fit's fingerprint (a checkpoint of
            another fit is ignored), and whether to continue from it.
        stop_after: tests: return after this many iterations, as a kill would (the checkpoint stays).
    """
    from cloudfit.errors import CloudfitInputError
    from cloudfit.fit.checkpoint import load_checkpoint, save_checkpoint
    from forward.krylov import clear_warm_starts

    # the solves inside the model warm-start from the previous render (forward.krylov.warm_starts):
    # start cold here and after every checkpoint, so a resumed round repeats this one exactly
    clear_warm_starts()
    model0 = views[0][0]
    dtype = model0.dtype
    iters = int(options.texture_iters or 0)
    t0 = time.perf_counter()
    with torch.no_grad():
        grid0 = model0.density_grid(state)
    spec = grid0.spec
    box = [list(spec.lower), list(spec.upper)]
    x = softplus_inv(start_density(views, grid0)).to(dtype).requires_grad_(True)
    opt = torch.optim.Adam([x], lr=float(options.texture_lr))
    history: list = []
    best: dict = dict(image_loss=math.inf, x=x.detach().clone(), iteration=0)
    start, elapsed_before, last_dt = 0, 0.0, 0.0
    ckpt = Path(outdir) / TEXTURE_CHECKPOINT if outdir is not None else None
    if resume and ckpt is not None and ckpt.is_file():
        try:
            ck = load_checkpoint(ckpt)
        except CloudfitInputError:  # unreadable or of another version: start the round afresh
            ck = {}
            ckpt.unlink()
        if ck.get("fingerprint") == fingerprint and tuple(ck["x"].shape) == tuple(x.shape) and ck.get("box") == box:
            with torch.no_grad():
                x.copy_(ck["x"])
            opt.load_state_dict(ck["adam"])
            history, start = list(ck["history"]), int(ck["iteration"])
            best = dict(image_loss=float(ck["best_image_loss"]), x=ck["best_x"], iteration=int(ck["best_iteration"]))
            elapsed_before, last_dt = float(ck["elapsed_s"]), float(ck["last_dt"])
    resumed_from = start

    def elapsed() -> float:
        return elapsed_before + time.perf_counter() - t0

    def render_all(xx: torch.Tensor):
        """(summed image loss, [(image, alpha)] per view) of the density softplus(xx)."""
        grid = DensityGrid(F.softplus(xx), spec)
        total, images = xx.new_zeros(()), []
        for model, data, loss_fn in views:
            img, alpha, _ = model.render_grid(state, grid, data.width, data.height, data.level, None)
            total = total + loss_fn.total(img).to(xx.dtype)
            images.append((img, alpha))
        return total, images

    limit = float(options.texture_time_limit_s)
    stopped = "texture_iters"
    for it in range(start, iters):
        if limit > 0 and elapsed() + last_dt > limit:
            stopped = "texture_time_limit_s"
            break
        t_it = time.perf_counter()
        opt.zero_grad()
        li, _ = render_all(x)
        loss = li + float(options.texture_smooth) * smoothness(x)
        if not torch.isfinite(loss):
            stopped = "non-finite loss"
            break
        loss.backward()
        value = float(li.detach())
        if value < best["image_loss"]:  # the iterate this loss belongs to, before the step
            best = dict(image_loss=value, x=x.detach().clone(), iteration=it)
        opt.step()
        last_dt = time.perf_counter() - t_it
        history.append(dict(iteration=it + 1, image_loss=value, loss=float(loss.detach()), time_s=elapsed()))
        done = it + 1
        if options.checkpoint_every and done % options.checkpoint_every == 0 and done < iters:
            clear_warm_starts()  # with or without a checkpoint file, so both runs are the same run
            if ckpt is None:
                continue
            save_checkpoint(ckpt, dict(fingerprint=fingerprint, box=box, x=x.detach().clone(), adam=opt.state_dict(),
                                       history=history, iteration=done, best_image_loss=best["image_loss"],
                                       best_x=best["x"], best_iteration=best["iteration"], elapsed_s=elapsed(),
                                       last_dt=last_dt))
            if stop_after is not None and done >= stop_after:
                return TextureResult(DensityGrid(F.softplus(x.detach()), spec), [], history, dict(killed=True))
    with torch.no_grad():
        # the last step's iterate has not been evaluated yet: once, and its images kept if it is the best
        images = None
        if history and stopped != "non-finite loss":
            value_t, imgs = render_all(x)
            if float(value_t) < best["image_loss"]:
                best = dict(image_loss=float(value_t), x=x.detach().clone(), iteration=len(history))
                images = imgs
        density = DensityGrid(F.softplus(best["x"]), spec)
        if images is None:
            images = render_all(best["x"])[1]
        images = [(img.double().numpy(), alpha.double().numpy()) for img, alpha in images]
    info = dict(iterations=len(history), best_iteration=int(best["iteration"]), stopped_by=stopped,
                image_loss_start=history[0]["image_loss"] if history else None,
                image_loss=best["image_loss"] if history else None, lr=float(options.texture_lr),
                smooth=float(options.texture_smooth), shape=list(spec.shape), voxels=spec.num_voxels,
                resumed_from=resumed_from, time_s=elapsed())
    if ckpt is not None and ckpt.is_file():
        ckpt.unlink()
    return TextureResult(density, images, history, info)
