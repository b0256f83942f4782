"""Scattering orders >= 2, per voxel, for the renderer (``RenderSettings.multiple_scattering``).

Methods:
* ``reference_pattern``: the paper's 2nd + 3rd order by the reference pattern (as written).
* ``diffusion``: all orders >= 2 from the diffusion solve (``forward.diffusion``).
* ``reference_pattern+diffusion``: the pattern's 2nd + 3rd order plus the diffusion's estimate of
  what lies beyond them, max(J_diffusion - (J2 + J3), 0) per voxel.
* ``auto``: builds the pattern, estimates the energy left beyond 3rd order from the ratio of the
  cloud's 3rd to 2nd order (a geometric tail q^4/(1-q) of the order series with q = E3/E2, relative
  to E1 + E2 + E3 + tail) and adds the diffusion only when that share exceeds 5 %; it reports which.

Everything is computed on a grid ``ms_downsample`` times coarser than the density grid (multiple
scattering is smooth) and interpolated back trilinearly to the voxel centres.

The view direction is the camera's central ray; for wide fields of view this is an approximation
(the phase angle at the last scattering varies across the image; see docs/multiple-scattering.md).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from forward.diffusion import diffusion_multiple_scattering
from forward.grid import GridSpec, sample_grid
from forward.phase import mean_cosine, phase_function
from forward.reference_pattern import apply_reference_pattern, build_reference_pattern


def downsample(field: torch.Tensor, spec: GridSpec, factor: int) -> tuple[torch.Tensor, GridSpec]:
    """Box-average a (nx, ny, nz) field by ``factor`` (padding the far faces with zeros)."""
    if factor == 1:
        return field, spec
    pads = [(-n) % factor for n in field.shape]
    f = F.pad(field, (0, pads[2], 0, pads[1], 0, pads[0]))
    coarse = F.avg_pool3d(f[None, None], factor)[0, 0]
    h = spec.spacing
    upper = tuple(lo + n * hh * factor for lo, n, hh in zip(spec.lower, coarse.shape, h))
    return coarse, GridSpec(spec.lower, upper, tuple(coarse.shape))


def upsample(coarse: torch.Tensor, coarse_spec: GridSpec, spec: GridSpec) -> torch.Tensor:
    if coarse_spec == spec:
        return coarse
    return sample_grid(coarse, coarse_spec, spec.voxel_centres(coarse.device, coarse.dtype))


def _float(x) -> float:
    return float(torch.as_tensor(x).detach())


def higher_order_source(extinction, tau_sun, spec: GridSpec, medium, sun_direction, camera, settings):
    """Per-voxel sources of the orders >= 2, radiance per unit sun irradiance, (nx, ny, nz) each, keyed
    "sun_order2", "sun_order3" (pattern), "sun_beyond_3rd" (diffusion on top of the pattern) or
    "sun_diffusion" (diffusion alone); and an info dict saying what was done."""
    method = settings.multiple_scattering
    info: dict[str, object] = {"multiple_scattering": method}
    view = camera.look_at - camera.position
    view = (view / view.norm()).to(extinction.dtype)
    sigma_c, cspec = downsample(extinction, spec, settings.ms_downsample)
    trans_c, _ = downsample(torch.exp(-tau_sun), spec, settings.ms_downsample)
    info["ms_grid"] = list(cspec.shape)
    cloud = sigma_c > 1e-3 * sigma_c.max().clamp_min(1e-30)
    mean_ext = _float(sigma_c[cloud].mean()) if bool(cloud.any()) else 0.0
    # the pattern's choice of paths is discrete: quantise its uniform extinction to 3 significant
    # digits so that a tiny change of the cloud (a gradient check, a small optimiser step) keeps the
    # same kept set
    mean_ext = float(f"{mean_ext:.3g}")
    parts: dict[str, torch.Tensor] = {}
    j2 = j3 = None
    if method in ("reference_pattern", "reference_pattern+diffusion", "auto"):
        pattern = build_reference_pattern(mean_ext, cspec.spacing, sun_direction, view, medium.albedo, medium.g,
                                          medium.phase_model, medium.rayleigh_fraction, size=settings.pattern_size,
                                          ratio=settings.pattern_ratio, max_order=min(settings.max_order, 3))
        j2, j3 = apply_reference_pattern(sigma_c, trans_c, cspec.spacing, pattern, settings.pattern_paths,
                                         settings.pattern_seed)
        info["pattern"] = {k: v for k, v in pattern.stats.items()}
        parts["sun_order2"] = j2
        if pattern.weight3.numel():
            parts["sun_order3"] = j3
    use_diffusion = method in ("diffusion", "reference_pattern+diffusion")
    if method == "auto":
        # energy of each order in the view direction over the whole cloud
        p1 = phase_function((sun_direction * view).sum(), medium.g, medium.phase_model, medium.rayleigh_fraction)
        e1 = _float((sigma_c * torch.as_tensor(medium.albedo) * p1 * trans_c).sum())
        e2, e3 = _float((sigma_c * j2).sum()), _float((sigma_c * j3).sum())
        q = min(e3 / e2, 0.98) if e2 > 0 else 0.0
        tail = e3 * q / (1 - q)
        share = tail / max(e1 + e2 + e3 + tail, 1e-30)
        info["estimated_share_beyond_3rd_order"] = share
        use_diffusion = share > 0.05
        info["chosen"] = "reference_pattern+diffusion" if use_diffusion else "reference_pattern"
    if use_diffusion:
        gm = mean_cosine(medium.phase_model, torch.as_tensor(medium.g, dtype=sigma_c.dtype), medium.rayleigh_fraction)
        jd, dinfo = diffusion_multiple_scattering(sigma_c, trans_c, cspec.spacing, sun_direction, view, medium.albedo, gm)
        info["diffusion"] = dinfo
        if method == "diffusion":
            parts["sun_diffusion"] = jd
        else:
            parts["sun_beyond_3rd"] = (jd - sum(parts.values())).clamp_min(0.0)
    return {k: upsample(v, cspec, spec) for k, v in parts.items()}, info


def sky_higher_order_source(extinction, spec: GridSpec, medium, sky, camera, settings) -> tuple[torch.Tensor, dict]:
    """Orders >= 2 of sky light (the paper ignores them): the diffusion solve of
    ``forward.diffusion`` with the sky's first scattering as its source, one solve per colour.

    Source per voxel: albedo (1 - g_m) sigma sum_l t_l^(1 - albedo g_m) E_l, with E_l the RGB
    irradiance of sky element l and t_l the cloud's transmittance towards it (similarity scaling as
    for the sun). Returns (3, nx, ny, nz) radiance and info."""
    from forward.diffusion import diffusion_multiple_scattering
    from forward.sky_light import as_radiance_function, element_intensities, element_transmittances, sky_elements

    import math

    dtype = extinction.dtype
    sigma_c, cspec = downsample(extinction, spec, settings.ms_downsample)
    elements = sky_elements(settings.sky_elements, dtype=dtype, device=extinction.device)
    view = camera.look_at - camera.position
    view = (view / view.norm()).to(dtype)
    # isotropic phase: intensities are E_l / (4 pi)
    irradiance = 4 * math.pi * element_intensities(view, as_radiance_function(sky), elements, g=0.0,
                                                   phase_model="isotropic", rayleigh_fraction=0.0)  # (K, 3)
    t = element_transmittances(sigma_c, cspec, elements)  # (K, ...)
    gm = mean_cosine(medium.phase_model, torch.as_tensor(medium.g, dtype=dtype), medium.rayleigh_fraction)
    out = []
    info = {}
    for c in range(3):
        # the diffusion code takes a sun transmittance T and builds its source from T^(1 - albedo g_m);
        # hand it the element-weighted equivalent so that the source is sum_l E_l t_l^(1 - albedo g_m)
        weighted = (irradiance[:, c].reshape(-1, 1, 1, 1) * t.clamp_min(1e-30) ** (1 - torch.as_tensor(medium.albedo, dtype=dtype) * gm)).sum(0)
        j, info = diffusion_multiple_scattering(sigma_c, weighted, cspec.spacing, -view, view, medium.albedo, gm,
                                                source_is_reduced=True)
        out.append(upsample(j, cspec, spec))
    return torch.stack(out, 0), info
