"""Scattering orders >= 2, per voxel, for the renderer (``RenderSettings.multiple_scattering``).

Methods:
* ``reference_pattern``: the paper's 2nd + 3rd order by the reference pattern (as written).
* ``diffusion``: all orders >= 2 from the diffusion solve (``forward.diffusion``).
* ``reference_pattern+diffusion``: the pattern's 2nd + 3rd order plus the diffusion's estimate of
  what lies beyond them, max(J_diffusion - (J2 + J3), 0) per ray-march sample.
* ``discrete_ordinates``: the delta-M discrete-ordinates solve (``forward.ordinates``).
* ``auto`` is resolved by ``forward.render.render`` before it gets here: the cheapest of these whose
  error, estimated on a preview, meets ``render.tolerance`` (``forward.auto``).

Everything is computed on a grid ``ms_downsample`` times coarser than the density grid (multiple
scattering is smooth) and interpolated back trilinearly to the voxel centres.

View direction: the diffusion's source is kept as phi and the flux vector (4 channels, see
``forward.diffusion.diffusion_source``) and evaluated with every ray-march sample's own ray
direction. The reference pattern is built for the camera's central ray, as in the paper; for wide
fields of view this is an approximation (the phase angle at the last scattering varies across the
image; measured in docs/multiple-scattering.md).

Sources are (C, nx, ny, nz): C = 1 for a source already evaluated towards the camera, C = 4 for a
directional one; ``sources_at_samples`` turns the interpolated channels into per-sample values.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import cast

import torch
import torch.nn.functional as F

from forward.diffusion import diffusion_source, evaluate_directional
from forward.grid import GridSpec, Shape3, Vec3, sample_grid
from forward.phase import mean_cosine
from forward.reference_pattern import apply_reference_pattern, build_reference_pattern


def downsample(field: torch.Tensor, spec: GridSpec, factor: int) -> tuple[torch.Tensor, GridSpec]:
    """Box-average a (nx, ny, nz) field by ``factor`` (padding the far faces with zeros)."""
    if factor == 1:
        return field, spec
    pads = [(-n) % factor for n in field.shape]
    f = F.pad(field, (0, pads[2], 0, pads[1], 0, pads[0]))
    coarse = F.avg_pool3d(f[None, None], factor)[0, 0]
    h = spec.spacing
    upper = tuple(lo + n * hh * factor for lo, n, hh in zip(spec.lower, coarse.shape, h, strict=True))
    return coarse, GridSpec(spec.lower, cast(Vec3, upper), cast(Shape3, tuple(coarse.shape)))


def downsample_seen_by_scatterers(field: torch.Tensor, extinction: torch.Tensor, spec: GridSpec,
                                  factor: int) -> torch.Tensor:
    """Extinction-weighted box average sum(sigma f) / sum(sigma) of a lighting field (e.g. the sun's
    transmittance), so that coarse sigma x coarse f = the box average of sigma f: the light that the
    fine cells actually scatter. (A plain average of the transmittance over a cell that straddles the
    cloud's surface mixes the clear air's T = 1 with the thick cloud's small T and overestimates the
    scattered light several times: measured R = 1.09 (!) for a tau-100 slab at ms_downsample 2.)
    Cells without extinction take the plain average."""
    if factor == 1:
        return field
    num, _ = downsample(extinction * field, spec, factor)
    den, _ = downsample(extinction, spec, factor)
    plain, _ = downsample(field, spec, factor)
    ok = den > 1e-12 * den.max().clamp_min(1e-30)
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), plain)


def upsample(coarse: torch.Tensor, coarse_spec: GridSpec, spec: GridSpec) -> torch.Tensor:
    """Trilinear interpolation of a coarse (nx, ny, nz) or (C, nx, ny, nz) field to ``spec``'s voxel
    centres (same layout)."""
    if coarse_spec == spec:
        return coarse
    out = sample_grid(coarse, coarse_spec, spec.voxel_centres(coarse.device, coarse.dtype))
    return out if coarse.dim() == 3 else out.movedim(-1, 0)


def ordinates_dtype(dtype: torch.dtype, tol: float) -> torch.dtype:
    """Precision of the discrete-ordinates solve: the render's own (float32 sweeps are 2.3x faster
    than float64 on the cumulus, and agree with them to 5e-4 at the default GMRES tolerance 1e-3),
    but float64 for float64 renders and for tolerances below 1e-5 (float32 GMRES stalls near its
    rounding; the fit's uncertainties ask for 1e-7)."""
    return torch.float64 if dtype == torch.float64 or tol < 1e-5 else dtype


def _float(x) -> float:
    return float(torch.as_tensor(x).detach())


def higher_order_source(extinction, tau_sun, spec: GridSpec, medium, sun_direction, camera, settings,
                        towards_eye: bool = False):
    """Per-voxel sources of the orders >= 2, radiance per unit sun irradiance, (C, nx, ny, nz) each,
    keyed "sun_order2", "sun_order3" (pattern, C = 1), "sun_beyond_3rd" (the diffusion's directional
    source, C = 4; ``sources_at_samples`` subtracts the pattern's orders from it), "sun_diffusion"
    (diffusion alone, C = 4) or "sun_ordinates" (C = M harmonics, or C = 1 already evaluated towards
    the camera's eye with ``towards_eye``: ``forward.ordinates.project_towards_eye``); and an info
    dict saying what was done."""
    method = settings.multiple_scattering
    from forward.render import MULTIPLE_SCATTERING_METHODS

    known = tuple(m for m in MULTIPLE_SCATTERING_METHODS if m not in ("none", "auto"))  # render() resolves auto
    if method not in known:
        raise ValueError(f"render.multiple_scattering must be one of {known} here, got {method!r}")
    info: dict[str, object] = {"multiple_scattering": method}
    view = camera.look_at - camera.position
    view = (view / view.norm()).to(extinction.dtype)
    sigma_c, cspec = downsample(extinction, spec, settings.ms_downsample)
    sun_t = torch.exp(-tau_sun)
    trans_c = downsample_seen_by_scatterers(sun_t, extinction, spec, settings.ms_downsample)
    info["ms_grid"] = list(cspec.shape)
    cloud = sigma_c > 1e-3 * sigma_c.max().clamp_min(1e-30)
    mean_ext = _float(sigma_c[cloud].mean()) if bool(cloud.any()) else 0.0
    # the pattern's choice of paths is discrete: quantise its uniform extinction to 3 significant
    # digits so that a tiny change of the cloud (a gradient check, a small optimiser step) keeps the
    # same kept set
    mean_ext = float(f"{mean_ext:.3g}")
    parts: dict[str, torch.Tensor] = {}
    j2 = j3 = None
    if method in ("reference_pattern", "reference_pattern+diffusion"):
        pattern = build_reference_pattern(mean_ext, cspec.spacing, sun_direction, view, medium.albedo, medium.g,
                                          medium.phase_model, medium.rayleigh_fraction, size=settings.pattern_size,
                                          ratio=settings.pattern_ratio, max_order=min(settings.max_order, 3))
        j2, j3 = apply_reference_pattern(sigma_c, trans_c, cspec.spacing, pattern, settings.pattern_paths,
                                         settings.pattern_seed)
        info["pattern"] = {k: v for k, v in pattern.stats.items()}
        parts["sun_order2"] = j2[None]
        if pattern.weight3.numel():
            parts["sun_order3"] = j3[None]
    use_diffusion = method in ("diffusion", "reference_pattern+diffusion")
    if method == "discrete_ordinates":
        from forward.ordinates import ordinates_source

        dt = ordinates_dtype(extinction.dtype, settings.ordinates_tol)
        scaled_t = _scaled_sun_beam(extinction, tau_sun, spec, medium, settings)
        coeff, oinfo = ordinates_source(sigma_c.to(dt), cspec.spacing, torch.as_tensor(medium.albedo, dtype=dt), medium,
                                        scaled_t.to(dt), sun_direction.to(dt), n=settings.ordinates_n,
                                        tol=settings.ordinates_tol, interpolation=settings.ordinates_interpolation)
        info["ordinates"] = oinfo
        coeff = _towards_eye(coeff, cspec, camera.position if towards_eye else None)
        parts["sun_ordinates"] = coeff[0].to(extinction.dtype)
    if use_diffusion:
        gm = mean_cosine(medium.phase_model, torch.as_tensor(medium.g, dtype=sigma_c.dtype), medium.rayleigh_fraction)
        # the similarity-scaled beam T^(1 - albedo g_m), averaged as the scatterers see it
        albedo = torch.as_tensor(medium.albedo, dtype=sigma_c.dtype)
        reduced = torch.exp(-(1 - albedo * gm) * tau_sun.clamp_min(0.0))
        reduced_c = downsample_seen_by_scatterers(reduced, extinction, spec, settings.ms_downsample)
        jd, dinfo = diffusion_source(sigma_c, reduced_c, cspec.spacing, medium.albedo, gm, source_is_reduced=True,
                                     direct=trans_c, reference_spacing=spec.spacing)
        info["diffusion"] = dinfo
        parts["sun_diffusion" if method == "diffusion" else "sun_beyond_3rd"] = jd
    return {k: upsample(v, cspec, spec) for k, v in parts.items()}, info


def _scaled_sun_beam(extinction, tau_sun, spec: GridSpec, medium, settings) -> torch.Tensor:
    """The delta-M scaled beam exp(-f' tau_sun) on the multiple-scattering grid, as its scatterers see it."""
    from forward.ordinates import delta_m_scaling

    factor = delta_m_scaling(medium, medium.albedo, settings.ordinates_n).factor.to(tau_sun.dtype)
    return downsample_seen_by_scatterers(torch.exp(-factor * tau_sun.clamp_min(0.0)), extinction, spec,
                                         settings.ms_downsample)


def _towards_eye(coeff: torch.Tensor, cspec: GridSpec, eye: torch.Tensor | None) -> torch.Tensor:
    """(C, M, ...) coefficients, or with an eye (C, 1, ...) already summed towards it."""
    if eye is None:
        return coeff
    from forward.ordinates import project_towards_eye

    return project_towards_eye(coeff, cspec, eye)[:, None]


def sources_at_samples(values: dict[str, torch.Tensor], ray_direction: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-sample source values (S,) from interpolated source channels (S, C) (C = 1, or 4 for a
    directional source evaluated with the sample's ray direction (S, 3)); "sun_beyond_3rd" becomes
    max(J_diffusion - J2 - J3, 0). Everything is clamped at 0."""
    out = {}
    for name, v in values.items():
        out[name] = evaluate_directional(v, ray_direction) if v.shape[-1] == 4 else v[..., 0].clamp_min(0.0)
    if "sun_beyond_3rd" in out:
        lower = sum(out[k] for k in ("sun_order2", "sun_order3") if k in out)
        out["sun_beyond_3rd"] = (out["sun_beyond_3rd"] - lower).clamp_min(0.0)
    return out


def sky_higher_order_source(extinction, spec: GridSpec, medium, sky, camera, settings) -> tuple[torch.Tensor, dict]:
    """Orders >= 2 of sky light (the paper ignores them): the diffusion solve of
    ``forward.diffusion`` with the sky's first scattering as its source, the three colours solved
    together.

    Source per voxel: albedo (1 - g_m) sigma sum_l t_l^(1 - albedo g_m) E_l, with E_l the RGB
    irradiance of sky element l and t_l the cloud's transmittance towards it (similarity scaling as
    for the sun). Returns (3, 4, nx, ny, nz): per colour the directional source of
    ``forward.diffusion.diffusion_source`` (radiance), and info."""
    import math

    from forward.sky_light import as_radiance_function, element_intensities, element_transmittances, sky_elements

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
    # the diffusion code takes a sun transmittance T and builds its source from T^(1 - albedo g_m);
    # hand it the element-weighted equivalent so that the source is sum_l E_l t_l^(1 - albedo g_m),
    # one right-hand side per colour, solved together (the operator does not depend on the colour)
    a_gm = 1 - torch.as_tensor(medium.albedo, dtype=dtype) * gm
    reduced = torch.einsum("kc,k...->c...", irradiance, t.clamp_min(1e-30) ** a_gm)  # (3, nx, ny, nz)
    direct = torch.einsum("kc,k...->c...", irradiance, t)
    j, info = diffusion_source(sigma_c, reduced, cspec.spacing, medium.albedo, gm, source_is_reduced=True,
                               direct=direct, reference_spacing=spec.spacing)
    return torch.stack([upsample(j[c], cspec, spec) for c in range(3)], 0), info


def sky_shapes(sky, dtype) -> tuple[Callable[[torch.Tensor], torch.Tensor], torch.Tensor]:
    """The sky as a sum of angular shapes times colours: radiance(d) = sum_j shape_j(d) colour_j.
    Returns (shapes: callable directions (K, 3) -> (K, J), colours (J, 3)). A ``ConstantSky`` is one
    shape (two with a ground radiance: the upper and the lower hemisphere), so the ordinates solve,
    linear in its boundary source, carries J = 1 or 2 channels instead of three colours (exact, and
    exactly differentiable in the radiances); any other sky is its three colours (J = 3)."""
    from forward.sky_light import as_radiance_function

    rad = getattr(sky, "radiance", None)
    if rad is not None and not callable(rad):
        up = torch.as_tensor(rad).to(dtype).reshape(3)
        ground = getattr(sky, "ground_radiance", None)
        if ground is None:
            return (lambda d: torch.ones(d.shape[0], 1, dtype=d.dtype, device=d.device)), up[None]
        below = lambda d: (d[:, 2:3] < 0).to(d.dtype)  # noqa: E731 (the convention of as_radiance_function)
        return (lambda d: torch.cat([1 - below(d), below(d)], 1)), torch.stack([up, torch.as_tensor(ground).to(dtype)])
    radiance = as_radiance_function(sky)
    return radiance, torch.eye(3, dtype=dtype)


def sky_ordinates_source(extinction, spec: GridSpec, medium, sky, settings,
                         eye: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """All orders of sky light from the discrete-ordinates solve (``forward.ordinates``): the sky's
    radiance enters at the grid's faces in every direction of the quadrature (its K directions are
    the sky elements), no beam. Returns (J, M, nx, ny, nz) source-function coefficients of the
    scaled problem (integrate with sigma') per sky shape (with ``eye``: (J, 1, nx, ny, nz), already
    evaluated towards it, ``forward.ordinates.project_towards_eye``), the shapes' colours (J, 3)
    (``sky_shapes``: radiance = sum_j J_j colour_j) and info."""
    fields, colours, info = _ordinates_with_sky(extinction, None, spec, medium, None, sky, settings, eye)
    return fields, colours, info


def sun_and_sky_ordinates_source(extinction, tau_sun, spec: GridSpec, medium, sun_direction, sky, settings,
                                 eye: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
    """The sun's orders >= 2 (``higher_order_source``'s "sun_ordinates") and all orders of the sky
    light (``sky_ordinates_source``) from ONE discrete-ordinates solve: the same operator, the sun's
    beam and the sky's faces as 1 + J channels of one right-hand side, so every GMRES iteration is
    one sweep (on the fit's small grids a sweep's cost is mostly per plane, not per channel).
    Returns (sun (M or 1, nx, ny, nz), sky (J, M or 1, nx, ny, nz), colours (J, 3), info)."""
    fields, colours, info = _ordinates_with_sky(extinction, tau_sun, spec, medium, sun_direction, sky, settings, eye)
    return fields[0], fields[1:], colours, info


def _ordinates_with_sky(extinction, tau_sun, spec: GridSpec, medium, sun_direction, sky, settings, eye):
    from forward.ordinates import ordinates_source

    dt = ordinates_dtype(extinction.dtype, settings.ordinates_tol)
    sigma_c, cspec = downsample(extinction, spec, settings.ms_downsample)
    shapes, colours = sky_shapes(sky, extinction.dtype)

    def boundary(directions):  # (K, 3) towards the sky -> (K, J) radiance per shape
        return shapes(directions.to(extinction.dtype)).to(dt)

    beam = None if tau_sun is None else _scaled_sun_beam(extinction, tau_sun, spec, medium, settings).to(dt)
    coeff, info = ordinates_source(sigma_c.to(dt), cspec.spacing, torch.as_tensor(medium.albedo, dtype=dt), medium,
                                   beam, None if sun_direction is None else sun_direction.to(dt), n=settings.ordinates_n,
                                   boundary_radiance=boundary, tol=settings.ordinates_tol,
                                   interpolation=settings.ordinates_interpolation)
    info = dict(info, sky_shapes=int(colours.shape[0]), ms_grid=list(cspec.shape))
    coeff = _towards_eye(coeff, cspec, eye)
    fields = torch.stack([upsample(coeff[c].to(extinction.dtype), cspec, spec) for c in range(coeff.shape[0])], 0)
    return fields, colours, info
