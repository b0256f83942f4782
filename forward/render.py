"""The differentiable renderer: density grid -> optical properties -> lighting -> scattering
orders -> ray-marched image.

First-order scattering of sunlight is evaluated exactly at every ray-march sample: the sun's
optical depth is interpolated trilinearly from the per-voxel sweep and the phase function is taken
at the exact angle between the sun and that pixel's ray (paper section 3.4, step 3). Higher orders
and sky light are per-voxel radiance sources, interpolated trilinearly along the rays.

    L(pixel) = sum_segments T_before (1 - exp(-sigma ds)) [J_sun1 + J_higher + J_sky]
               + T_cloud L_sky(ray direction)

with J_sun1 = albedo p(sun . ray) exp(-tau_sun) E_sun (radiance units).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from forward.camera import PinholeCamera
from forward.grid import DensityGrid, sample_grid
from forward.lights import ConstantSky, Medium, Sun, constant_sky_radiance
from forward.ordinates import INTERPOLATIONS as ORDINATES_INTERPOLATIONS
from forward.phase import phase_function
from forward.raymarch import composite, ray_box_interval, ray_samples
from forward.transmittance import optical_depth_towards
from forward.types import Image, ImageMap, PerRay

FIRST_ORDER_METHODS = ("exact", "midpoint")
MULTIPLE_SCATTERING_METHODS = ("none", "reference_pattern", "reference_pattern+diffusion", "diffusion",
                               "discrete_ordinates", "auto")


@dataclass
class RenderSettings:
    """Typed render options.

    step_voxels: ray-march segment length in units of the smallest voxel edge.
    multiple_scattering: how orders >= 2 are computed (see ``forward.orders``); "none" = single
        scattering only.
    sky_elements: number K of sky elements for sky light on the cloud (paper eq. 7); 0 = off.
    sky_view_grid: the element intensities (phase function towards the eye) are computed for an
        n x n grid of view directions across the image and interpolated bilinearly to every pixel
        (measured interpolation error: +2.7 % at 7.5 deg node spacing); 1 = the camera's central
        ray for every pixel, as the paper does (measured: the cumulus's edges 15-17 % too dark at
        fov 30, docs/sky.md).
    max_orders / pattern options are read by ``forward.orders``.
    first_order: "exact" (default; forward/first_order.py: exact in optically thick voxels) or
        "midpoint" (the plain march, faster, 11-85 % low at sigma h 0.5-4 per voxel). With
        multiple_scattering = "discrete_ordinates" the first order is the TMS one (the delta-M
        scaled optical depths except for the forward peak, see render()), so components["sun_single"]
        is then the scaled problem's first order, not the plain single scattering ("none" gives that).
    sun_near_voxels: first_order = exact: voxel edges of each sun path integrated exactly.
    ordinates_n, ordinates_tol: multiple_scattering = "discrete_ordinates"
        (forward/ordinates.py): angular resolution n (2 n^2 directions, delta-M at degree n) and the
        GMRES tolerance; with sky_elements > 0 the sky goes through the same solve.
    ordinates_interpolation: how the sweep reads the upwind plane, "quadratic" (default; second
        order laterally) or "linear" (bilinear, numerically diffusive: on the three-view Mitsuba
        set it made the clouds' shadowed sides brighter, docs/multiple-scattering.md).
    tolerance: multiple_scattering = "auto": the target relative RMSE per cloud pixel; auto picks
        the cheapest method and angular resolution whose error, estimated on a preview, meets it
        (forward/auto.py; the result's info["auto"] says what it chose and why).
    """

    step_voxels: float = 0.5
    multiple_scattering: str = "none"
    sky_elements: int = 0
    sky_view_grid: int = 16
    pattern_size: int = 11
    pattern_ratio: float = 0.8
    pattern_paths: int | None = None  # n1 of the paper's stochastic selection; None = all kept paths
    pattern_seed: int = 0
    ms_downsample: int = 2
    max_order: int = 3
    aerial_perspective: bool = True
    first_order: str = "exact"
    sun_near_voxels: float = 8.0
    ordinates_n: int = 4
    ordinates_tol: float = 1e-3
    ordinates_interpolation: str = "quadratic"
    tolerance: float = 0.05

    def __post_init__(self) -> None:
        if not self.step_voxels > 0:
            raise ValueError(f"render.step_voxels must be > 0, got {self.step_voxels}")
        if self.multiple_scattering not in MULTIPLE_SCATTERING_METHODS:
            raise ValueError(f"render.multiple_scattering must be one of {MULTIPLE_SCATTERING_METHODS}, "
                             f"got {self.multiple_scattering!r}")
        if self.sky_elements < 0:
            raise ValueError(f"render.sky_elements must be >= 0, got {self.sky_elements}")
        if self.first_order not in FIRST_ORDER_METHODS:
            raise ValueError(f"render.first_order must be one of {FIRST_ORDER_METHODS}, got {self.first_order!r}")
        if not 0.0 < self.sun_near_voxels <= 64.0:
            raise ValueError(f"render.sun_near_voxels must be in (0, 64], got {self.sun_near_voxels}")
        if not 2 <= self.ordinates_n <= 16:
            raise ValueError(f"render.ordinates_n must be in 2..16, got {self.ordinates_n}")
        if not 0.0 < self.ordinates_tol < 1.0:
            raise ValueError(f"render.ordinates_tol must be in (0, 1), got {self.ordinates_tol}")
        if self.ordinates_interpolation not in ORDINATES_INTERPOLATIONS:
            raise ValueError(f"render.ordinates_interpolation must be one of {ORDINATES_INTERPOLATIONS}, "
                             f"got {self.ordinates_interpolation!r}")
        if not 0.0 < self.tolerance < 1.0:
            raise ValueError(f"render.tolerance must be in (0, 1), got {self.tolerance}")
        if self.sky_view_grid < 1:
            raise ValueError(f"render.sky_view_grid must be >= 1, got {self.sky_view_grid}")


@dataclass
class RenderResult:
    """Image (H, W, 3) linear radiance, transmittance (H, W) of the cloud along each pixel's ray,
    alpha = 1 - transmittance, depth (H, W) km (expected distance to the scattering events, 0 where
    empty), ``components`` per light path ((H, W, 3) each), ``timings`` seconds per stage and
    ``info`` (e.g. what the multiple-scattering method chose)."""

    radiance: Image
    transmittance: ImageMap
    depth: ImageMap
    components: dict[str, Image] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    info: dict[str, object] = field(default_factory=dict)

    @property
    def alpha(self) -> ImageMap:
        return 1.0 - self.transmittance

    def numpy(self):
        """The image as a (H, W, 3) float64 numpy array (detached, on the CPU)."""
        return self.radiance.detach().to("cpu", torch.float64).numpy()


def extinction_field(density: DensityGrid, medium: Medium) -> torch.Tensor:
    """Extinction coefficient (km^-1) at voxel centres: extinction_scale x density, (nx, ny, nz)."""
    return torch.as_tensor(medium.extinction_scale, dtype=density.values.dtype,
                           device=density.values.device) * density.values


def _sky_radiance(sky, directions: torch.Tensor) -> torch.Tensor:
    if isinstance(sky, ConstantSky):
        return constant_sky_radiance(sky, directions)
    return sky.radiance(directions).to(directions.dtype)


def _aerial_perspective(sky, eye, directions, depth, alpha, block: int = 4):
    """The air between eye and cloud, (transmittance, in-scatter) (H, W, 3) each. The air varies
    slowly across the image, so large images evaluate it on blocks of ``block`` x ``block`` pixels
    (alpha-weighted mean depth and mean direction per block) and interpolate bilinearly."""
    H, W = depth.shape
    if H * W <= 64 * 64 or H < 2 * block or W < 2 * block:
        return sky.aerial_perspective(eye, directions, depth)
    import torch.nn.functional as F

    def pool(x):  # (H, W, C) -> (h, w, C)
        return F.avg_pool2d(x.permute(2, 0, 1)[None], block, ceil_mode=True)[0].permute(1, 2, 0)

    a = alpha[..., None].clamp_min(0.0)
    wsum = pool(a)
    d_block = torch.where(wsum > 1e-6, pool(a * depth[..., None]) / wsum.clamp_min(1e-6), torch.zeros_like(wsum))[..., 0]
    dir_block = pool(directions)
    dir_block = dir_block / dir_block.norm(dim=-1, keepdim=True)
    t_b, in_b = sky.aerial_perspective(pool(eye), dir_block, d_block)

    def up(x):
        return F.interpolate(x.permute(2, 0, 1)[None], size=(H, W), mode="bilinear", align_corners=False)[0].permute(1, 2, 0)

    return up(t_b), up(in_b)


def _view_grid(camera: PinholeCamera, n: int, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """(node directions (V, 3), per-pixel bilinear weights (H*W, V)) for an n x n grid of view
    directions at pixel centres spanning the image (corners included); n = 1: the central ray."""
    H, W = camera.height, camera.width
    device = camera.position.device  # the weights live where the camera's rays do (CUDA too)
    if n == 1 or H < 2 or W < 2:
        view = camera.look_at - camera.position
        return (view / view.norm()).to(dtype)[None], torch.ones(H * W, 1, dtype=dtype, device=device)
    _, d = camera.generate_rays()
    ix = torch.round(torch.linspace(0, W - 1, n)).long().to(d.device)
    iy = torch.round(torch.linspace(0, H - 1, n)).long().to(d.device)
    nodes = d[iy][:, ix].reshape(-1, 3).to(dtype)  # (n * n, 3), row-major over (y, x)

    def axis_weights(count: int, idx: torch.Tensor) -> torch.Tensor:  # (count, n) hat functions
        pos = torch.arange(count, dtype=dtype, device=device)
        w = torch.zeros(count, n, dtype=dtype, device=device)
        for j in range(n - 1):
            a, b = float(idx[j]), float(idx[j + 1])
            inside = (pos >= a) & (pos <= b) if j == n - 2 else (pos >= a) & (pos < b)
            f = (pos - a) / max(b - a, 1e-9)
            w[inside, j] = (1 - f)[inside]
            w[inside, j + 1] = f[inside]
        return w

    wy, wx = axis_weights(H, iy), axis_weights(W, ix)
    weights = (wy[:, None, :, None] * wx[None, :, None, :]).reshape(H * W, n * n)
    return nodes, weights


def _check_render_memory(density: DensityGrid, settings: RenderSettings) -> None:
    """Refuse (``forward.budget``) a render whose grid-sized arrays would not fit: about 24 for the
    optical properties, the sun sweep and its backward, 2 per sky element, 60 for multiple scattering."""
    from forward.budget import check_memory

    itemsize = torch.finfo(density.values.dtype).bits // 8
    per_voxel = 24 + 2 * settings.sky_elements + (60 if settings.multiple_scattering != "none" else 0)
    nx, ny, nz = density.spec.shape
    check_memory(float(density.spec.num_voxels) * itemsize * per_voxel,
                 f"rendering a {nx}x{ny}x{nz} grid ({per_voxel} grid-sized arrays)",
                 "lower density.resolution (or render.sky_elements, render.multiple_scattering)")


def render(
    density: DensityGrid,
    medium: Medium,
    sun: Sun,
    sky,
    camera: PinholeCamera,
    settings: RenderSettings | None = None,
    ray_hull: tuple[PerRay, PerRay] | None = None,
) -> RenderResult:
    """Render the cloud seen by ``camera``.

    Args:
        density: density grid (dimensionless) with its world bounds.
        medium: optical properties; extinction = medium.extinction_scale x density (km^-1).
        sun: direction towards the sun (3,) and irradiance at the cloud (3,).
        sky: a ``ConstantSky`` or an object with ``radiance(directions) -> (..., 3)`` (e.g. the
            atmosphere's sky, which may also provide ``aerial_perspective``).
        camera: the pinhole camera.
        settings: render options.
        ray_hull: optional per-ray (t_near, t_far) (H*W,) to skip empty space (e.g. from the
            metaballs' bounding spheres, ``forward.metaballs.ray_metaball_hull``).
    """
    settings = settings or RenderSettings()
    settings.__post_init__()  # re-validate: fields may have been changed after construction
    if settings.multiple_scattering == "auto":
        from forward.auto import choose_settings

        resolved, report, result = choose_settings(density, medium, sun, sky, camera, settings, ray_hull)
        if result is None:  # rendered on a smaller preview, or a gradient is wanted: render it now
            result = render(density, medium, sun, sky, camera, resolved, ray_hull)
        result.info["auto"] = report
        result.info["chosen"] = report["chosen"]
        result.timings = {"auto_choice": report["seconds"], **result.timings}
        return result
    _check_render_memory(density, settings)
    timings: dict[str, float] = {}
    info: dict[str, object] = {}
    spec = density.spec
    dtype, device = density.values.dtype, density.values.device
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = timings.get(name, 0.0) + now - clock
        clock = now

    sun_dir = sun.direction.to(dtype) / sun.direction.to(dtype).norm()
    irradiance = sun.irradiance.to(dtype)
    albedo = torch.as_tensor(medium.albedo, dtype=dtype, device=device)

    # optical properties
    extinction = extinction_field(density, medium)
    lap("optical_properties")

    # lighting: sun optical depth at every voxel
    tau_sun = optical_depth_towards(extinction, spec, sun_dir)
    lap("sun_transmittance")

    channels = [extinction, tau_sun]
    names = ["extinction", "tau_sun"]
    # the discrete-ordinates source functions per field: (C, M, nx, ny, nz) spherical-harmonic
    # coefficients, gathered channels-last per ray-march sample (forward.ordinates.evaluate_along_rays),
    # or (C, 1, nx, ny, nz) already summed towards the eye (then sampled like any other channel)
    ordinates_fields: dict[str, torch.Tensor] = {}

    # the ordinates' source functions are summed towards the eye on the grid where the direction to
    # the eye is smooth across a cell (forward.ordinates.project_towards_eye), else per sample
    towards_eye = False
    if settings.multiple_scattering == "discrete_ordinates":
        from forward.ordinates import towards_eye_is_smooth

        towards_eye = towards_eye_is_smooth(spec, camera.position, settings.ordinates_n, settings.ms_downsample)
        info["ordinates_towards_eye"] = towards_eye

    # scattering orders >= 2 (per unit sun irradiance), computed on the grid; with the ordinates and
    # sky light, the sun's and the sky's solves are one (forward.orders.sun_and_sky_ordinates_source)
    if settings.multiple_scattering == "discrete_ordinates" and settings.sky_elements > 0:
        from forward.orders import sun_and_sky_ordinates_source

        sun_do, sky_do, sky_colours, joint_info = sun_and_sky_ordinates_source(
            extinction, tau_sun, spec, medium, sun_dir, sky, settings, eye=camera.position if towards_eye else None)
        info.update(multiple_scattering="discrete_ordinates", ms_grid=joint_info["ms_grid"], ordinates=joint_info,
                    sky_ordinates=joint_info)
        ordinates_fields["sun_ordinates"] = sun_do[None]
        ordinates_fields["sky_ordinates"] = sky_do  # all of the sky light: no sky elements
        lap("multiple_scattering")
    elif settings.multiple_scattering != "none":
        from forward.orders import higher_order_source

        higher, ms_info = higher_order_source(extinction, tau_sun, spec, medium, sun_dir, camera, settings,
                                              towards_eye=towards_eye)
        info.update(ms_info)
        for name, source_field in higher.items():  # (C, nx, ny, nz): C = 1, or 4 for a directional source
            if name == "sun_ordinates":  # (M or 1, nx, ny, nz): sampled channels-last, below
                ordinates_fields["sun_ordinates"] = source_field[None]
                continue
            channels.extend(list(source_field))
            names.extend([name] * source_field.shape[0])
        lap("multiple_scattering")

    # sky light on the cloud (paper eq. 7): sum_l I_l(view) t_l(x). The K per-voxel transmittances
    # t_l are interpolated along the rays; the element intensities I_l depend on each pixel's view
    # direction through the phase function: computed on an n x n grid of directions across the image
    # and interpolated per pixel. sum_s w_s sum_l t_l I_l = sum_l I_l (sum_s w_s t_l), so the march
    # composites the K transmittances and the intensities are applied per ray.
    sky_intensity = None
    # (with the ordinates the sky is their solve's boundary source, all its orders, above)
    if settings.sky_elements > 0 and settings.multiple_scattering != "discrete_ordinates":
        from forward.sky_light import sky_light_terms

        node_dirs, node_weights = _view_grid(camera, settings.sky_view_grid, dtype)
        t_sky, node_I = sky_light_terms(extinction, spec, medium, sky, node_dirs, settings.sky_elements)
        sky_intensity = torch.einsum("rv,vkc->rkc", node_weights.to(dtype), node_I)  # (R, K, 3)
        channels.extend(list(t_sky))
        names.extend(["sky_t"] * t_sky.shape[0])
        lap("sky_light")
        uses_diffusion = "diffusion" in str(info.get("chosen", settings.multiple_scattering))
        if uses_diffusion:
            from forward.orders import sky_higher_order_source

            sky_ms, _ = sky_higher_order_source(extinction, spec, medium, sky, camera, settings)  # (3, 4, ...)
            channels.extend(list(sky_ms.flatten(0, 1)))
            names.extend(["sky_multiple"] * 12)
            lap("sky_multiple_scattering")

    # the per-segment arrays: the sampled channels, points, sources and what autograd keeps of them
    itemsize = torch.finfo(dtype).bits // 8
    if towards_eye:  # one channel per field, sampled with the others
        for name, projected in ordinates_fields.items():
            channels.extend(list(projected[:, 0]))
            names.extend([name] * projected.shape[0])
    bytes_per_segment = itemsize * (3 * len(channels) + 48)
    if ordinates_fields and not towards_eye:  # per sample: 8 corner indices and weights, the harmonics, the fields' values
        fields = sum(f.shape[0] for f in ordinates_fields.values())
        bytes_per_segment += 8 * 8 + itemsize * (8 + settings.ordinates_n**2 + 3 * fields)
    voxel_data = torch.stack(channels, 0)

    # camera rays
    origins, directions = camera.generate_rays()
    origins = origins.reshape(-1, 3).to(dtype)
    directions = directions.reshape(-1, 3).to(dtype)
    t_near, t_far = ray_box_interval(origins, directions, spec)
    if ray_hull is not None:
        t_near = torch.maximum(t_near, ray_hull[0].to(dtype))
        t_far = torch.minimum(t_far, ray_hull[1].to(dtype))
    step = settings.step_voxels * min(spec.spacing)
    samples = ray_samples(origins, directions, t_near, t_far, step, bytes_per_segment)
    lap("rays")

    # per-sample values
    values = sample_grid(voxel_data, spec, samples.points)  # (S, C)
    sigma = values[:, 0].clamp_min(0.0)
    ray_dir = directions[samples.ray_index]
    cos_sun = (ray_dir * sun_dir).sum(-1)
    phase = phase_function(cos_sun, medium.g, medium.phase_model, medium.rayleigh_fraction)
    if settings.first_order == "exact":
        from forward.first_order import exact_single_scattering

        dtau, sun_factor, fo_info = exact_single_scattering(samples, origins, directions, extinction, tau_sun, spec,
                                                            sun_dir, sigma, settings.sun_near_voxels)
        info["first_order"] = fo_info
    else:
        dtau, sun_factor = sigma * samples.length, torch.exp(-values[:, 1].clamp_min(0.0))
    # with the discrete ordinates the first order follows Nakajima and Tanaka's TMS (as DISORT does):
    # the scaled solve's orders >= 2 start from the scaled first order, so the paths whose other
    # scatterings all fall in the truncated forward peak belong to the first order: the phase
    # function is attenuated with the scaled optical depths (sun and camera), except for its forward
    # peak, which the scaling moves into the unscattered beam: that part keeps the true depths (the
    # whole p with scaled depths, full TMS, measured +200 % looking at the sun through a tau-10 slab
    # at n = 4). The peak is p - (1 - f) p' (``forward.ordinates.kept_phase``) clamped to [0, p], in
    # the forward hemisphere, ramped in from cos = 0 to 0.5 (the truncated series p' rings at large
    # angles, where p is no peak). Without this the ordinates were 8 % too dark on the cumulus at
    # n = 4 (Mitsuba, docs/multiple-scattering.md).
    tms = settings.multiple_scattering == "discrete_ordinates"
    single_phase = phase
    if tms:
        from forward.ordinates import delta_m_scaling, kept_phase

        dm = delta_m_scaling(medium, medium.albedo, settings.ordinates_n, device=device)
        scale = dm.factor.to(dtype)
        peak = torch.minimum((phase - kept_phase(dm, cos_sun)).clamp_min(0.0), phase) * (2 * cos_sun).clamp(0.0, 1.0)
        if settings.first_order == "exact":
            # the scaled pass's own segment optical thicknesses composite everything of the scaled
            # medium (its refinement of thick segments differs from the unscaled pass's on ~1 % of them)
            dtau_scaled, scaled_sun_factor, _ = exact_single_scattering(samples, origins, directions, scale * extinction,
                                                                        scale * tau_sun, spec, sun_dir, scale * sigma,
                                                                        settings.sun_near_voxels)
        else:
            dtau_scaled, scaled_sun_factor = scale * dtau, torch.exp(-scale * values[:, 1].clamp_min(0.0))
        kept_single = albedo * (phase - peak) * scaled_sun_factor / scale  # composited with sigma' = scale x sigma
        single_phase = peak
    single = albedo * single_phase * sun_factor  # per unit irradiance
    sources = [single[:, None] * irradiance]
    comp_names = ["sun_single"]
    sun_names = list(dict.fromkeys(n for n in names if n.startswith("sun_") and n != "sun_ordinates"))
    if sun_names:
        from forward.orders import sources_at_samples

        channel_index = {n: [k for k, m in enumerate(names) if m == n] for n in sun_names}
        per_sample = sources_at_samples({n: values[:, channel_index[n]] for n in sun_names}, ray_dir)
        for name in sun_names:
            sources.append(per_sample[name][:, None] * irradiance)
            comp_names.append(name)
    n_sky_t = names.count("sky_t")
    if n_sky_t:
        k = names.index("sky_t")
        sky_t_samples = values[:, k : k + n_sky_t].clamp(0.0, 1.0)  # composited below, (S, K)
    if "sky_multiple" in names:
        from forward.diffusion import evaluate_directional

        k = names.index("sky_multiple")
        sky_ms = values[:, k : k + 12].reshape(-1, 3, 4)
        sources.append(evaluate_directional(sky_ms, ray_dir[:, None, :]))
        comp_names.append("sky_multiple")
    if n_sky_t:
        sources.append(sky_t_samples)
    source = torch.cat(sources, 1)  # (S, 3 * n_components [+ K])
    radiance_parts, transmittance, weight = composite(samples, dtau, source)
    scaled_parts = {}
    t_background = transmittance
    do_names = [n for n in ("sun_ordinates", "sky_ordinates") if n in ordinates_fields]
    if do_names:
        # the discrete-ordinates orders belong to the delta-M scaled medium: composited with
        # sigma' = scale x sigma (forward/ordinates.py), sun and sky in one pass
        from forward.grid import trilinear_corners
        from forward.ordinates import evaluate_along_rays, real_spherical_harmonics

        if towards_eye:  # already summed towards the eye: sampled with the other channels
            j_all = torch.cat([values[:, [k for k, m in enumerate(names) if m == n]] for n in do_names], 1)
        else:  # harmonics per ray (-ray_dir: the light travelling to the eye), gathered per sample
            table = torch.cat([ordinates_fields[n] for n in do_names], 0)  # (C, M, nx, ny, nz)
            table = table.flatten(2).permute(2, 0, 1)  # (V, C, M), channels-last
            corners, corner_weights = trilinear_corners(spec, samples.points)
            Y_rays = real_spherical_harmonics(settings.ordinates_n - 1, -directions)
            j_all = evaluate_along_rays(table, corners, corner_weights, Y_rays[samples.ray_index])  # (S, C)
        do_sources = []
        start = 0
        for name in do_names:
            j = j_all[:, start : start + ordinates_fields[name].shape[0]]
            start += ordinates_fields[name].shape[0]
            j = j * irradiance if name == "sun_ordinates" else j @ sky_colours.to(j)  # the sky's shapes into RGB
            do_sources.append(j.clamp_min(0.0))
        do_sources.append(kept_single[:, None] * irradiance)  # the first order's scaled part (TMS, above)
        scaled_names = [*do_names, "sun_single_kept"]
        rad_do, t_scaled, _ = composite(samples, dtau_scaled, torch.cat(do_sources, 1))
        for i, name in enumerate(scaled_names):
            scaled_parts[name] = rad_do[:, 3 * i : 3 * i + 3]
        if "sky_ordinates" in ordinates_fields:
            # delta-M keeps the forward-peak-scattered sky light in the transmitted beam: the sky
            # behind the cloud is seen through T' = exp(-sigma' s) (reported as "sky_forward_peak",
            # the part of the background beyond T)
            t_background = t_scaled
    lap("ray_march")

    R = origins.shape[0]
    H, W = camera.height, camera.width
    components = {name: radiance_parts[:, 3 * i : 3 * i + 3].reshape(H, W, 3) for i, name in enumerate(comp_names)}
    components.update({name: v.reshape(H, W, 3) for name, v in scaled_parts.items()})
    if "sun_single_kept" in components:  # one first order (TMS, above)
        components["sun_single"] = components["sun_single"] + components.pop("sun_single_kept")
    if n_sky_t:  # sum_l I_l(ray) x (the ray's composited transmittance towards element l)
        composited_t = radiance_parts[:, 3 * len(comp_names):]  # (R, K)
        sky_first = torch.einsum("rk,rkc->rc", composited_t, sky_intensity)
        components["sky_light"] = sky_first.reshape(H, W, 3)
    scattered = sum(components.values())
    depth_num = torch.zeros(R, dtype=dtype, device=device).index_add(0, samples.ray_index, weight * samples.t_mid)
    alpha = 1.0 - transmittance
    depth = torch.where(alpha > 1e-6, depth_num / torch.where(alpha > 1e-6, alpha, torch.ones_like(alpha)),
                        torch.zeros_like(alpha))
    background = _sky_radiance(sky, directions).reshape(H, W, 3)
    T_img = transmittance.reshape(H, W)
    T_bg = t_background.reshape(H, W)  # T, or the delta-M T' where the sky's forward peak is kept in it
    depth_img = depth.reshape(H, W)
    if settings.aerial_perspective and hasattr(sky, "aerial_perspective"):
        # eq. 3: cloud light dimmed by the air in front of it plus the air's own in-scatter; the sky
        # behind the cloud is what the eye sees of the sky, so background pixels are the sky itself.
        air_t, air_in = _aerial_perspective(sky, origins.reshape(H, W, 3), directions.reshape(H, W, 3), depth_img,
                                            1.0 - T_img)
        image = background * T_bg[..., None] + (1.0 - T_bg[..., None]) * air_in + air_t * scattered
        components = {k: air_t * v for k, v in components.items()}
        components["air_inscatter"] = (1.0 - T_bg[..., None]) * air_in
    else:
        image = scattered + background * T_bg[..., None]
    components["background"] = background * T_img[..., None]
    if t_background is not transmittance:
        components["sky_forward_peak"] = background * (T_bg - T_img)[..., None]
    lap("composite")
    return RenderResult(image, T_img, depth_img, components, timings, info)
