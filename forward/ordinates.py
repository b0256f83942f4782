"""Discrete ordinates for the orders >= 2 (``render.multiple_scattering = "discrete_ordinates"``): a
deterministic radiative-transfer solve whose angular resolution can be raised until it converges.

The method is SHDOM's in its essentials (Evans 1998), on the coarse multiple-scattering grid:

* **delta-M scaling** of the phase function at the angular resolution: with Legendre moments chi_l
  of the phase function (chi_0 = 1) and L = n - 1 the highest degree kept, the forward peak
  f = chi_{L+1} is taken out of the scattering, sigma' = (1 - albedo f) sigma,
  albedo' = (1 - f) albedo / (1 - albedo f), chi'_l = (chi_l - f) / (1 - f);
* **discrete ordinates**: a product quadrature of n Gauss-Legendre cosines x 2n azimuths (K = 2 n^2
  directions), exact for products of spherical harmonics up to degree 2n - 1;
* **spherical-harmonics source**: the source function in direction Omega is
  J(x, Omega) = albedo' sum_lm chi'_l phi_lm(x) Y_lm(Omega) + albedo' p'(Omega . -s) E T'(x),
  with phi_lm the moments of the diffuse radiance and the last term the first scattering of the
  delta-M scaled sun beam T' = exp(-tau'_sun);
* **short characteristics**: every direction is swept plane by plane along its dominant axis
  (upwind to downwind); a cell centre's radiance comes from the point where its characteristic
  crosses the previous plane (biquadratic interpolation there by default, bilinear as an option:
  bilinear smears the radiance laterally plane after plane, a numerical diffusion that brightened
  the shadowed sides of the three-view Mitsuba clouds) with the exact integral of a source linear
  along the characteristic;
* **Krylov solve**: the moments solve (I - T) phi = b, with T a sweep of the scattering source and
  b the sweep of the beam source (and of the sky's radiance entering at the grid faces), by
  restarted GMRES; gradients by the adjoint solve (``implicit_linear_solve``), never through the
  iterations.

The camera integrates the orders >= 2 source albedo' sum chi'_l phi_lm Y_lm(view) with the scaled
extinction sigma' (the TMS idea: single scattering is the renderer's exact first order with the full
phase function; only orders >= 2 come from the scaled solve). Cost per sweep: O(K voxels (L+1)^2);
memory: O(K voxels) for the per-direction attenuation factors plus O(restart x (L+1)^2 voxels) for
GMRES.

Energy: the sweep scatters the radiance at the cells' centres and takes the source linear between
them, so it is not conservative where cells are optically thick: at albedo 1 it emits 7-16 % more
than the beam deposits on the fits' grids of the acceptance clouds (``forward.ordinates_balance``;
docs/multiple-scattering.md, "Energy balance of the sweep", where a conservative variant is
measured further from Mitsuba on the three-view targets at the fits' grid).
"""

from __future__ import annotations

import functools
import math
import time
from typing import NamedTuple

import torch

from forward.krylov import implicit_linear_solve
from forward.sweep import INTERPOLATIONS, SweepGeometry, sweep, sweep_transpose  # noqa: F401 (re-exported)

# ---------------------------------------------------------------------------------------------
# angles: quadrature, spherical harmonics, Legendre moments, delta-M


def quadrature(n: int, dtype=torch.float64, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Product quadrature: n Gauss-Legendre cosines x 2n azimuths. Returns directions (K, 3) and
    weights (K,) summing to 4 pi, K = 2 n^2."""
    mu_t, w_t = _gauss_legendre(int(n))
    mu = torch.tensor(mu_t, dtype=dtype, device=device)
    wmu = torch.tensor(w_t, dtype=dtype, device=device)
    n_phi = 2 * int(n)
    phi = (torch.arange(n_phi, dtype=dtype, device=device) + 0.5) * (2 * math.pi / n_phi)
    s = torch.sqrt((1 - mu * mu).clamp_min(0.0))
    dirs = torch.stack([s[:, None] * torch.cos(phi)[None, :], s[:, None] * torch.sin(phi)[None, :],
                        mu[:, None].expand(-1, n_phi)], -1).reshape(-1, 3)
    weights = (wmu[:, None] * (2 * math.pi / n_phi)).expand(-1, n_phi).reshape(-1)
    return dirs, weights


#: sub-directions per quadrature cell (a side x side midpoint grid, uniform in solid angle) over
#: which the sky's radiance entering the grid is averaged (``quadrature_cells``)
BOUNDARY_CELL_SIDE = 8


def quadrature_cells(n: int, side: int = BOUNDARY_CELL_SIDE, dtype=torch.float64, device=None) -> torch.Tensor:
    """The solid-angle cell of each direction of ``quadrature(n)``, as (K, side^2, 3) unit
    directions uniform in solid angle within it: cosines in the Gauss cell [e_i, e_i + w_i]
    (e_0 = -1, so the horizon mu = 0 is a cell edge for even n and for every n the cells tile
    [-1, 1]), azimuths in the node's sector of 2 pi / (2 n). Each cell's solid angle is its
    direction's weight, so the mean of a radiance over a cell times the weight is its exact integral
    over the cell up to the midpoint rule."""
    _, w_t = _gauss_legendre(int(n))
    edges = [-1.0]
    for w_i in w_t:
        edges.append(edges[-1] + w_i)
    lo = torch.tensor(edges[:-1], dtype=dtype, device=device)
    width = torch.tensor(w_t, dtype=dtype, device=device)
    t = (torch.arange(side, dtype=dtype, device=device) + 0.5) / side  # (side,) midpoints in [0, 1]
    mu = (lo[:, None] + width[:, None] * t[None, :]).clamp(-1.0, 1.0)  # (n, side)
    n_phi = 2 * int(n)
    dphi = 2 * math.pi / n_phi
    phi = (torch.arange(n_phi, dtype=dtype, device=device)[:, None] + t[None, :]) * dphi  # (2n, side)
    s = torch.sqrt((1 - mu * mu).clamp_min(0.0))
    # (n, 2n, side_mu, side_phi, 3), the node order of ``quadrature``: cosine-major, then azimuth
    d = torch.stack([s[:, None, :, None] * torch.cos(phi)[None, :, None, :],
                     s[:, None, :, None] * torch.sin(phi)[None, :, None, :],
                     mu[:, None, :, None].expand(-1, n_phi, -1, side)], -1)
    return d.reshape(int(n) * n_phi, side * side, 3)


def boundary_source(boundary_radiance, n: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """(K, J) radiance entering the grid along each direction of ``quadrature(n)``: the mean of
    ``boundary_radiance`` (directions (P, 3) towards the sky -> (P, J)) over the direction's
    solid-angle cell (``quadrature_cells``), looking back along it. Point samples at the K nodes
    miss the bright horizon and the sun's aureole of the atmosphere's sky: over the sphere, the
    cumulus preset's atmosphere sky integrated by the nodes was 15 % (n = 4) and 12 % (n = 6) below
    its integral over the cells (red; blue 13 % and 8 %)."""
    cells = quadrature_cells(n, dtype=dtype, device=device)  # (K, S, 3)
    K, S = cells.shape[:2]
    return boundary_radiance(-cells.reshape(K * S, 3)).to(dtype).reshape(K, S, -1).mean(1)


def real_spherical_harmonics(l_max: int, dirs: torch.Tensor) -> torch.Tensor:
    """Orthonormal real spherical harmonics Y_lm of the unit vectors ``dirs`` (..., 3), degree
    0..l_max, m = -l..l in that order: (..., (l_max + 1)^2). The addition theorem holds:
    sum_m Y_lm(a) Y_lm(b) = (2 l + 1) / (4 pi) P_l(a . b)."""
    x = dirs[..., 2].clamp(-1.0, 1.0)
    s = torch.sqrt((1 - x * x).clamp_min(0.0))
    phi = torch.atan2(dirs[..., 1], dirs[..., 0])
    P = {}
    for m in range(l_max + 1):
        pmm = torch.ones_like(x)
        for k in range(1, m + 1):
            pmm = pmm * (2 * k - 1) * s
        P[(m, m)] = pmm
        if m + 1 <= l_max:
            P[(m + 1, m)] = x * (2 * m + 1) * pmm
        for l in range(m + 2, l_max + 1):
            P[(l, m)] = ((2 * l - 1) * x * P[(l - 1, m)] - (l + m - 1) * P[(l - 2, m)]) / (l - m)
    out = []
    for l in range(l_max + 1):
        for m in range(-l, l + 1):
            am = abs(m)
            norm = math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - am) / math.factorial(l + am))
            if m == 0:
                out.append(norm * P[(l, 0)])
            elif m > 0:
                out.append(math.sqrt(2) * norm * P[(l, am)] * torch.cos(am * phi))
            else:
                out.append(math.sqrt(2) * norm * P[(l, am)] * torch.sin(am * phi))
    return torch.stack(out, -1)


def degree_of_each_harmonic(l_max: int) -> list[int]:
    return [l for l in range(l_max + 1) for _ in range(2 * l + 1)]


def legendre_polynomials(l_max: int, x: torch.Tensor) -> torch.Tensor:
    """P_0..P_l_max at x: (l_max + 1, ...)."""
    p = [torch.ones_like(x), x]
    for l in range(2, l_max + 1):
        p.append(((2 * l - 1) * x * p[-1] - (l - 1) * p[-2]) / l)
    return torch.stack(p[: l_max + 1], 0)


@functools.lru_cache(maxsize=8)
def _gauss_legendre(nodes: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    import numpy as np

    mu, w = np.polynomial.legendre.leggauss(nodes)  # an eigenvalue problem: cached
    return tuple(mu.tolist()), tuple(w.tolist())


def phase_moments(medium, l_max: int, nodes: int = 1024, dtype=torch.float64) -> torch.Tensor:
    """Legendre moments chi_l = 2 pi int p(mu) P_l(mu) dmu of the medium's phase function (chi_0 = 1
    for a normalised one), l = 0..l_max, by Gauss-Legendre quadrature (differentiable in g)."""
    from forward.phase import phase_function

    mu_t, w_t = _gauss_legendre(int(nodes))
    mu = torch.tensor(mu_t, dtype=dtype)
    w = torch.tensor(w_t, dtype=dtype)
    g = torch.as_tensor(medium.g, dtype=dtype)
    rf = torch.as_tensor(medium.rayleigh_fraction, dtype=dtype)
    p = phase_function(mu, g, medium.phase_model, rf)
    return 2 * math.pi * (legendre_polynomials(l_max, mu) * (p * w)[None, :]).sum(-1)


def delta_m(chi: torch.Tensor, l_max: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Delta-M truncation at degree l_max: (f, chi'_0..l_max) with f = chi_{l_max + 1}."""
    f = chi[l_max + 1]
    return f, (chi[: l_max + 1] - f) / (1 - f)


class DeltaM(NamedTuple):
    """Delta-M scaling at angular resolution n: ``factor`` = sigma' / sigma = 1 - albedo f,
    ``albedo`` = albedo' = (1 - f) albedo / (1 - albedo f), ``chi`` = chi'_0..n-1, ``f`` = chi_n."""

    factor: torch.Tensor
    albedo: torch.Tensor
    chi: torch.Tensor
    f: torch.Tensor


def delta_m_scaling(medium, albedo, n: int, dtype=torch.float64, device=None) -> DeltaM:
    """The medium's delta-M scaling for spherical harmonics to degree n - 1 (differentiable in g and
    albedo). The solve and the camera march take it from here, so they cannot disagree."""
    chi = phase_moments(medium, n).to(dtype=dtype, device=device)
    f, chi_s = delta_m(chi, n - 1)
    albedo = torch.as_tensor(albedo, dtype=dtype, device=device)
    factor = 1 - albedo * f
    return DeltaM(factor, (1 - f) * albedo / factor, chi_s, f)


def truncated_phase(dm: DeltaM, cos_theta: torch.Tensor) -> torch.Tensor:
    """The delta-M truncated phase function p'(cos) = sum_{l < n} (2 l + 1) / (4 pi) chi'_l P_l(cos)
    (sr^-1, same shape and dtype as ``cos_theta``), normalised to 1 over the sphere."""
    L = dm.chi.shape[0] - 1
    lvec = torch.arange(L + 1, dtype=dm.chi.dtype, device=dm.chi.device)
    coeff = (2 * lvec + 1) / (4 * math.pi) * dm.chi  # (L + 1,)
    Pl = legendre_polynomials(L, cos_theta.to(dm.chi.dtype))  # (L + 1, ...)
    return (coeff.reshape(-1, *([1] * cos_theta.dim())) * Pl).sum(0).to(cos_theta.dtype)


def kept_phase(dm: DeltaM, cos_theta: torch.Tensor) -> torch.Tensor:
    """The part of the phase function that the delta-M scaled problem keeps, (1 - f) p'(cos) =
    sum_{l < n} (2 l + 1) / (4 pi) (chi_l - f) P_l(cos) (sr^-1, same shape as ``cos_theta``); the
    rest, p - (1 - f) p', is the forward peak that the scaling moves into the unscattered beam."""
    return ((1 - dm.f) * truncated_phase(dm, cos_theta)).to(cos_theta.dtype)


def truncated_beam_phase(dm: DeltaM, dirs: torch.Tensor, sun_direction: torch.Tensor) -> torch.Tensor:
    """(K,) ``truncated_phase`` from the sun's beam into each direction (K, 3) (``sun_direction``
    points towards the sun, the beam travels along its opposite); its quadrature integral is 1."""
    s = sun_direction.to(dirs.dtype) / sun_direction.to(dirs.dtype).norm()
    return truncated_phase(dm, (dirs * -s).sum(-1))


# ---------------------------------------------------------------------------------------------
# the multiple-scattering source


def ordinates_source(sigma: torch.Tensor, spacing, albedo, medium, scaled_sun_transmittance: torch.Tensor | None,
                     sun_direction: torch.Tensor | None, n: int = 4, boundary_radiance=None, tol: float = 1e-4,
                     max_iter: int = 300, restart: int = 30,
                     interpolation: str = "quadratic") -> tuple[torch.Tensor, dict]:
    """Orders >= 2 (sun: the beam's scattering of order >= 2; sky: all orders of the radiance entering
    at the faces) as source-function coefficients (C, M, nx, ny, nz), M = n^2: evaluate towards a
    direction v with ``evaluate_harmonics``; integrate along a camera ray with sigma' =
    ``delta_m_scaling(...).factor`` x sigma.

    Args:
        sigma: (nx, ny, nz) extinction (km^-1) on the (coarse) grid; spacing: its voxel edges (km).
        albedo: single-scattering albedo (scalar tensor); medium: for the phase function.
        scaled_sun_transmittance: (nx, ny, nz) the delta-M scaled beam exp(-tau'_sun) as the grid's
            scatterers see it, or None (no beam).
        sun_direction: (3,) towards the sun.
        n: angular resolution (n cosines x 2n azimuths, spherical harmonics to degree n - 1).
        boundary_radiance: callable(directions (P, 3) towards the sky) -> (P, J) radiance entering the
            grid, or None (no sky); each quadrature direction takes its mean over the direction's
            solid-angle cell (``quadrature_cells``), so a sky whose radiance varies within a cell
            (the sun's aureole, the horizon) enters with its cell's energy, not a point sample's.
        tol: GMRES's relative tolerance, tightened where a column is optically thick
            (``thick_column_tolerance``; info: ``tol_requested``, ``tol`` used).
        interpolation: of the upwind plane in the sweep, "quadratic" or "linear"
            (``forward.sweep._stencil_weights``).
    Returns:
        coefficients (C, M, nx, ny, nz) of the orders >= 2 source function (C = 1 for the sun per unit
        irradiance, J for the sky; with both, C = 1 + J: the sun's channel first, then the sky's,
        solved together so that every GMRES iteration is one sweep of all of them), and info.
        Each channel's right-hand side is scaled to unit norm for the solve (exact: the operator
        does not mix channels), so that GMRES's tolerance holds for each about equally.
    """
    from forward.budget import check_memory

    t0 = time.perf_counter()
    dtype, device = sigma.dtype, sigma.device
    L = int(n) - 1
    itemsize = torch.finfo(dtype).bits // 8
    V = sigma.numel()
    dirs, w = quadrature(n, dtype=dtype, device=device)
    bc: torch.Tensor | None = None
    if boundary_radiance is not None:
        bc = boundary_source(boundary_radiance, n, dtype, device).t().contiguous()  # (J, K)
    C = (scaled_sun_transmittance is not None) + (0 if bc is None else bc.shape[0])  # channels solved
    # per direction and cell: the sweep's e, A, B (kept), about 6 transient planes' worth and, per
    # channel, a direction group's source and radiance held whole (2); per channel, harmonic and
    # cell: GMRES's restart vectors and a few more (the warm start's solution and adjoint among them)
    check_memory(float(V) * (2 * n * n) * itemsize * (9 + 2 * C) + float(V) * n * n * C * itemsize * (restart + 6),
                 f"discrete ordinates on {tuple(sigma.shape)} cells x {2 * n * n} directions x {C} channels",
                 "lower render.ordinates_n or raise render.ms_downsample")
    Y = real_spherical_harmonics(L, dirs)
    dm = delta_m_scaling(medium, albedo, n, dtype, device)
    f, chi_s, albedo_s = dm.f, dm.chi, dm.albedo
    sigma_s = dm.factor * sigma
    degrees = torch.tensor(degree_of_each_harmonic(L), device=device)
    a_m = albedo_s * chi_s[degrees]  # (M,)
    geo = SweepGeometry(sigma_s, spacing, dirs, interpolation)
    column_tau = scaled_column_optical_depth(sigma_s.detach(), spacing)
    tol_used = thick_column_tolerance(tol, column_tau)
    beam: torch.Tensor | None = None
    beam_phase: torch.Tensor | None = None
    if scaled_sun_transmittance is not None:
        assert sun_direction is not None, "a sun beam needs sun_direction"
        beam_phase = truncated_beam_phase(dm, dirs, sun_direction)
        beam = (albedo_s * scaled_sun_transmittance.to(dtype))[None]
    if bc is not None and beam is not None:  # solved together: the sun's channel first, then the sky's
        beam = torch.cat([beam, beam.new_zeros((bc.shape[0],) + beam.shape[1:])], 0)
        bc = torch.cat([bc.new_zeros((1, bc.shape[1])), bc], 0)
    b = sweep(geo, Y, w, None, beam, beam_phase, bc)  # moments of the first-order (scaled) radiance
    # per channel to unit norm (a detached constant: exact in value and gradient)
    scale = b.detach().flatten(1).norm(dim=1).clamp_min(torch.finfo(dtype).tiny)[:, None, None, None, None]

    # the sweep geometry depends on sigma_s: give the adjoint its dependence through a wrapper that
    # rebuilds the geometry when gradients are needed
    def T_params(phi, a_m_, sigma_s_):
        g = geo if not torch.is_grad_enabled() or not sigma_s_.requires_grad else SweepGeometry(sigma_s_, spacing, dirs,
                                                                                                    interpolation)
        return sweep(g, Y, w, a_m_[None, :, None, None, None] * phi, None, None, None)

    def T_transpose(v, a_m_, sigma_s_):  # sigma_s_ has the values geo was built from
        return a_m_[None, :, None, None, None] * sweep_transpose(geo, Y, w, v)

    kind = "+".join(k for k, v in (("sun", beam), ("sky", bc)) if v is not None)
    phi, info = implicit_linear_solve(T_params, b / scale, (a_m, sigma_s), transpose=T_transpose, tol=tol_used,
                                      restart=restart, max_iter=max_iter, warm_key="ordinates:" + kind)
    coeff = a_m[None, :, None, None, None] * (phi * scale)
    info = dict(info, directions=int(dirs.shape[0]), harmonics=int(Y.shape[1]), delta_m_f=float(f.detach()),
                interpolation=interpolation,
                scaled_column_optical_depth=column_tau, tol_requested=float(tol), tol=tol_used,
                seconds=time.perf_counter() - t0)
    return coeff, info


# GMRES's relative residual is dominated by the brightest cells: in an optically thick column the
# slowly converging diffusion modes that carry the deep and transmitted light are still far off when
# it reports convergence. Measured on slabs (HG 0.85, albedo 0.99, sun overhead, n = 4, 100 cells,
# against DISORT; transmission's error at tol 1e-3 / 4e-4 / 1e-4 / 1e-5, in points):
#   tau 50 (scaled column 24): -2.9 / - / - / -0.7 (1e-6)      tau 62 (30): -4.2 / -2.6 / -0.9 / -0.7
#   tau 73 (35): -7.8 / -4.4 / -0.7 / -0.1                      tau 100 (48): -76 / - / -1.0 / +2.6
# So past a scaled column of THICK_COLUMN the tolerance is tightened by a decade per
# THICK_COLUMN_DECADE of column, down to THICK_TOL_FLOOR (float32 GMRES stalls below it; the
# discretisation's own error, +2.6 % at tau 100, is then what remains). Continuous in the column, so a
# fit whose cloud thickens does not see its loss jump; thin clouds (the cumulus preset's column is 11
# at n = 2, 19 at n = 4 by the all-axis maximum, so at most that) solve exactly as asked.
THICK_COLUMN = 20.0
THICK_COLUMN_DECADE = 10.0
THICK_TOL_FLOOR = 1e-5


def thick_column_tolerance(tol: float, column_tau: float) -> float:
    """The GMRES tolerance used for a requested ``tol`` on a grid whose
    ``scaled_column_optical_depth`` is ``column_tau``: ``tol`` up to THICK_COLUMN, then at most
    1e-3 x 10^(-(column - THICK_COLUMN) / THICK_COLUMN_DECADE), never below THICK_TOL_FLOOR (nor
    looser than ``tol``: a tighter request is kept). Continuous in the column for ``tol <= 1e-3``
    (the default); a looser request jumps to 1e-3 past THICK_COLUMN."""
    if column_tau <= THICK_COLUMN:
        return float(tol)
    cap = 1e-3 * 10.0 ** (-(column_tau - THICK_COLUMN) / THICK_COLUMN_DECADE)
    return float(min(tol, max(cap, THICK_TOL_FLOOR)))


def scaled_column_optical_depth(sigma_s: torch.Tensor, spacing) -> float:
    """How optically thick the grid is for diffusion: per axis the largest optical depth of the
    (scaled) extinction (nx, ny, nz) along any grid line of that axis (sum of sigma x spacing), and
    of those the smallest: light escapes a thick medium through its thinnest dimension, so a slab's
    value is its vertical optical depth however wide it is, and a tower's its width."""
    if not sigma_s.numel():
        return 0.0
    h = [float(v) for v in spacing]
    return min(float((sigma_s.sum(a) * h[a]).max()) for a in range(3))


def evaluate_harmonics(coeff: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """sum_m coeff[..., m] Y_m(direction) for per-sample coefficients (S, M) and directions (S, 3)."""
    l_max = int(round(math.sqrt(coeff.shape[-1]))) - 1
    return (coeff * real_spherical_harmonics(l_max, directions.to(coeff.dtype))).sum(-1)


def evaluate_along_rays(table: torch.Tensor, corners: torch.Tensor, weights: torch.Tensor, Y: torch.Tensor,
                        chunk: int = 32768) -> torch.Tensor:
    """Source functions at ray-march samples from coefficient fields stored channels-last.

    Args:
        table: (V, C, M) coefficients per voxel (C fields, M harmonics).
        corners, weights: (S, 8) trilinear corners and weights of each sample (``forward.grid.trilinear_corners``).
        Y: (S, M) spherical harmonics of each sample's direction.
    Returns:
        (S, C): sum over corners of weight x sum_m table[corner, c, m] Y[s, m]; the same as trilinear
        interpolation of the C x M fields followed by ``evaluate_harmonics``, with whole rows gathered
        per corner (autograd keeps only the indices, weights and harmonics)."""
    S = corners.shape[0]
    C, M = table.shape[1], table.shape[2]
    out = []
    for s0 in range(0, S, chunk):
        idx, w, y = corners[s0 : s0 + chunk], weights[s0 : s0 + chunk], Y[s0 : s0 + chunk]
        rows = table.index_select(0, idx.reshape(-1)).view(-1, 8 * C, M)
        j = torch.bmm(rows, y[:, :, None].to(rows.dtype))[..., 0].view(-1, 8, C)
        out.append((j * w[..., None].to(j.dtype)).sum(1))
    return torch.cat(out, 0) if out else table.new_zeros((0, C))


def towards_eye_is_smooth(spec, eye: torch.Tensor, n: int, cell_factor: int = 1, limit: float = 0.07) -> bool:
    """Whether ``project_towards_eye`` may replace the per-sample evaluation. The direction to the
    eye turns by at most delta = h sqrt(3) / d across a cell (h: the grid's largest spacing times
    ``cell_factor``, the multiple-scattering grid's coarsening; d: the eye's distance from the box),
    a degree-(n - 1) harmonic of it changes by about (n - 1) delta, and interpolating the product
    of coefficients and harmonics instead of the coefficients alone errs by about that times the
    coefficients' relative change across a cell (first order in h / d). Allowed while
    (n - 1) delta <= ``limit``: measured 1.1e-3 at most at 0.058 on a coarse two-ball cloud
    (tests/test_ordinates.py) and 6.5e-4 on the cumulus preset at n = 6 (0.055)."""
    lo = torch.tensor(spec.lower, dtype=torch.float64)
    hi = torch.tensor(spec.upper, dtype=torch.float64)
    e = eye.detach().to(torch.float64).cpu()
    d = float((e - e.clamp(lo, hi)).norm())
    return d > 0 and (n - 1) * max(spec.spacing) * cell_factor * math.sqrt(3) / d <= limit


def project_towards_eye(coeff: torch.Tensor, spec, eye: torch.Tensor) -> torch.Tensor:
    """Source functions towards a pinhole camera's eye, per voxel: (C, M, nx, ny, nz) coefficients ->
    (C, nx, ny, nz), J_c(x) = sum_m coeff[c, m](x) Y_m((eye - x) / |eye - x|).

    Every camera ray through x comes from the eye, so the light that reaches the eye from x travels
    along (eye - x) / |eye - x|: the harmonics can be summed on the grid once, and the march samples C
    channels instead of C x M (the per-sample sum costs 8 M multiply-adds per sample and field).
    Differs from the per-sample evaluation only by the trilinear interpolation of the harmonics
    across a cell (``towards_eye_is_smooth``). Differentiable in the coefficients and the eye."""
    x = spec.voxel_centres(coeff.device, coeff.dtype).reshape(-1, 3)
    v = eye.to(coeff.dtype) - x
    v = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    Y = real_spherical_harmonics(int(round(math.sqrt(coeff.shape[1]))) - 1, v)  # (V, M)
    return torch.einsum("cmv,vm->cv", coeff.flatten(2), Y).reshape(coeff.shape[0], *coeff.shape[2:])
