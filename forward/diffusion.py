"""All orders >= 2 from a diffusion (P1) solve on the grid: the part of multiple scattering that the
paper's truncation at 3rd order leaves out in optically thick clouds.

Diffuse fluence phi (per unit sun irradiance) obeys

    -div(D grad phi) + sigma_a phi = Q,      D = 1 / (3 sigma_tr)

with the similarity-scaled source Q = albedo (1 - g_m) sigma T_sun^(1 - albedo g_m) (the forward-
peaked part of each scattering, a fraction g_m, is kept in the sun's beam, which then decays with
sigma_tr only; g_m is the phase function's mean cosine), sigma_a = sigma (1 - albedo) and the
transport coefficient sigma_tr = sigma (1 - albedo g_m). The forward-peaked first moment of the
source (a -div(3 D g_m Q s) term) is left out: we measured it to blow up where the cloud is thin in
transport optical depth (D of the order of the cloud size). Clear-air cells (optical depth per cell
< 1e-3) hold phi = 0, and every face between cloud and clear air (or the grid's outside) carries the
Marshak vacuum condition (no diffuse light comes back in: outgoing flux = phi / 2 at the face). The
radiance source towards the camera (ray r) is then

    J_ms = albedo / (4 pi) * (phi - 3 g_m F . r),   F = -D grad phi,

clamped at 0, with F the flux of the discrete operator's faces (Marshak flux on faces to clear air)
and r each ray-march sample's own ray direction (``diffusion_source`` returns phi and F). The
isotropic part also carries the first diffuse scattering of the forward-peak-scattered beam (see
``diffusion_source``). Measured against the Monte Carlo reference on slabs (albedo 0.99, HG 0.85, sun
at 60 degrees; docs/multiple-scattering.md): reflected and transmitted fluxes of orders >= 2 within
1-8 % at tau 10-30 (tests/test_diffusion.py); reflected radiance of orders >= 2 -17 % to +34 % by
view direction at tau 5-50 (a P1 field cannot follow the azimuthal shape of the reflected light);
far off in forward transmission at tau <= 5 and in thin clouds, where diffusion does not hold.
The linear system is symmetric positive definite and solved by Jacobi-preconditioned
conjugate gradients; gradients use the adjoint solve (one more CG solve), not unrolled iterations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from forward.types import Float, ScalarLike, Tensor, Volume

#: a field on the grid, with optional leading dimensions for several right-hand sides, (..., nx, ny, nz)
Fields = Float[Tensor, "*rhs nx ny nz"]


def _pad_axis(x: torch.Tensor, axis: int) -> torch.Tensor:
    pad = [0, 0] * 3
    pad[2 * (2 - axis)] = 1
    pad[2 * (2 - axis) + 1] = 1
    return F.pad(x, pad)


def _face_coeff(D: torch.Tensor, cloud: torch.Tensor, axis: int, h: float) -> torch.Tensor:
    """Diffusion coefficient on the faces along ``axis`` (n_axis + 1 faces): the harmonic mean of D
    between two cloud cells; the Marshak (zero incoming flux) condition between a cloud cell and clear
    air or the grid's outside, which with the flux F = phi_face / 2 and F = D (phi_c - phi_face) /
    (h / 2) gives F = k phi_c / h with k = 2 D h / (4 D + h); 0 between clear-air cells."""
    Dp, cp = _pad_axis(D, axis), _pad_axis(cloud, axis)
    n = D.shape[axis] + 1
    a, b = Dp.narrow(axis, 0, n), Dp.narrow(axis, 1, n)
    ca, cb = cp.narrow(axis, 0, n), cp.narrow(axis, 1, n)
    both = ca * cb
    one = ca + cb - 2 * both
    d_side = a * ca + b * cb  # the cloud side's D where exactly one side is cloud
    harmonic = 2 * a * b / (a + b).clamp_min(1e-30)
    marshak = 2 * d_side * h / (4 * d_side + h)
    return both * harmonic + one * marshak


def apply_operator(D: Volume, sigma_a: Volume, phi: Fields, spacing: Sequence[float], cloud: Volume) -> Fields:
    """(A phi) = -div(D grad phi) + sigma_a phi on the cloud cells, with clear-air cells held at phi = 0
    (identity rows); D, sigma_a, cloud (nx, ny, nz), phi (..., nx, ny, nz) (leading dims: several
    right-hand sides). Symmetric positive definite."""
    return _apply(_face_coeffs(D, cloud, spacing), sigma_a, phi, spacing, cloud)


def _face_differences(x: torch.Tensor, axis: int) -> torch.Tensor:
    """x_left - x_right across every face along ``axis`` (n_axis + 1 faces, zero outside the grid);
    x (..., nx, ny, nz)."""
    pp = _pad_axis(x, axis)
    n = x.shape[axis - 3] + 1
    return pp.narrow(axis - 3, 0, n) - pp.narrow(axis - 3, 1, n)


def _face_coeffs(D, cloud, spacing) -> list[torch.Tensor]:
    """The three axes' face coefficients divided by h^2 (constant during a solve)."""
    return [_face_coeff(D, cloud, axis, spacing[axis]) / spacing[axis] ** 2 for axis in range(3)]


def _apply(ks, sigma_a, phi, spacing, cloud):
    phi_c = phi * cloud
    out = cloud * sigma_a * phi_c + (1 - cloud) * phi
    for axis in range(3):
        n, ax = cloud.shape[axis], axis - 3
        flux = ks[axis] * _face_differences(phi_c, axis)  # (face flux) / h
        out = out + cloud * (flux.narrow(ax, 1, n) - flux.narrow(ax, 0, n))
    return out


def _diagonal(D: torch.Tensor, sigma_a: torch.Tensor, spacing, cloud: torch.Tensor) -> torch.Tensor:
    diag = sigma_a.clone()
    for axis in range(3):
        k = _face_coeff(D, cloud, axis, spacing[axis])
        diag = diag + (k.narrow(axis, 1, D.shape[axis]) + k.narrow(axis, 0, D.shape[axis])) / spacing[axis] ** 2
    return cloud * diag + (1 - cloud)


def conjugate_gradient(D: Volume, sigma_a: Volume, b: Fields, spacing: Sequence[float], cloud: Volume,
                       max_iter: int = 400, tol: float = 1e-6) -> tuple[Fields, int, float]:
    """Jacobi-preconditioned CG for A x = b, b (..., nx, ny, nz): every leading index is an independent
    right-hand side with its own CG coefficients, iterated together (one operator application per
    iteration for all of them). Returns (x, iterations, largest relative residual)."""
    inv_diag = 1.0 / _diagonal(D, sigma_a, spacing, cloud)
    ks = _face_coeffs(D, cloud, spacing)

    def dot(u, v):
        return (u * v).sum((-3, -2, -1), keepdim=True)

    x = torch.zeros_like(b)
    r = b.clone()
    z = inv_diag * r
    p = z.clone()
    rz = dot(r, z)
    b_norm = dot(b, b).sqrt().clamp_min(1e-30)
    it = 0
    residual = float("inf")
    for it in range(1, max_iter + 1):  # noqa: B007 (the iteration count is returned after the loop)
        Ap = _apply(ks, sigma_a, p, spacing, cloud)
        alpha = rz / dot(p, Ap).clamp_min(1e-30)
        x = x + alpha * p
        r = r - alpha * Ap
        residual = float((dot(r, r).sqrt() / b_norm).max())
        if residual < tol:
            break
        z = inv_diag * r
        rz_new = dot(r, z)
        p = z + (rz_new / rz.clamp_min(1e-30)) * p
        rz = rz_new
    return x, it, residual


class _Solve(torch.autograd.Function):
    """x = A^-1 b by CG; ``info`` (a dict or None) receives the forward solve's cg_iterations,
    cg_residual and cg_converged (the caller's own object: nothing is kept on the class)."""

    @staticmethod
    def forward(ctx, D, sigma_a, b, spacing, cloud, max_iter, tol, info):
        with torch.no_grad():
            x, it, res = conjugate_gradient(D, sigma_a, b, spacing, cloud, max_iter, tol)
        ctx.save_for_backward(D, sigma_a, x, cloud)
        ctx.spacing, ctx.max_iter, ctx.tol = spacing, max_iter, tol
        if info is not None:
            info.update(cg_iterations=it, cg_residual=res, cg_converged=bool(res < tol))
        return x

    @staticmethod
    def backward(ctx, grad_x):
        D, sigma_a, x, cloud = ctx.saved_tensors
        spacing = ctx.spacing
        create_graph = torch.is_grad_enabled()  # a double backward (e.g. JVPs by the double-vjp trick)
        # adjoint: lam = A^-T grad_x = A^-1 grad_x (A is symmetric; clear-air rows are the identity), the
        # same solve applied through the differentiable op so that this backward is itself differentiable
        lam = _Solve.apply(D, sigma_a, grad_x, spacing, cloud, ctx.max_iter, ctx.tol, None)
        lc, xc = lam * cloud, x * cloud
        # dL/dtheta = -lam^T (dA/dtheta) x. sigma_a enters A as cloud sigma_a phi:
        g_sigma = -(cloud * lc * xc) if ctx.needs_input_grad[1] else None
        g_D = None
        if ctx.needs_input_grad[0]:
            # D enters through the face coefficients k (divided by h^2): lam^T A x contains
            # sum_faces k_f (dx)_f (dlam)_f, so dL/dD is the VJP of k(D) with cotangent -(dx dlam)
            with torch.enable_grad():
                D_in = D if D.requires_grad else D.detach().requires_grad_(True)
                ks = _face_coeffs(D_in, cloud, spacing)
                cot = []
                for axis in range(3):
                    prod = _face_differences(lc, axis) * _face_differences(xc, axis)
                    cot.append(-prod.sum(tuple(range(prod.dim() - 3))) if prod.dim() > 3 else -prod)
                (g_D,) = torch.autograd.grad(ks, D_in, grad_outputs=cot, create_graph=create_graph)
        if g_sigma is not None and g_sigma.dim() > 3:  # several right-hand sides share D and sigma_a
            g_sigma = g_sigma.sum(tuple(range(g_sigma.dim() - 3)))
        return g_D, g_sigma, lam, None, None, None, None, None


def solve_diffusion(D: Volume, sigma_a: Volume, b: Fields, spacing: Sequence[float], cloud: Volume, max_iter: int = 400,
                    tol: float = 1e-6, info: dict | None = None) -> Fields:
    """x = A^-1 b, differentiable in D, sigma_a and b through the adjoint (``cloud``: 1 on cloud
    cells, 0 on clear air, not differentiated); b may carry leading dims (several right-hand sides
    solved together). D, sigma_a, cloud (nx, ny, nz), b and x (..., nx, ny, nz).

    ``info``: an optional dict that receives the forward CG's ``cg_iterations`` (int),
    ``cg_residual`` (largest relative residual over the right-hand sides) and ``cg_converged``
    (residual < tol); the adjoint solves of the backward pass do not write to it."""
    return _Solve.apply(D, sigma_a, b, tuple(spacing), cloud, max_iter, tol, info)


def face_fluxes(D: Volume, phi: Fields, spacing: Sequence[float], cloud: Volume) -> Float[Tensor, "*rhs 3 nx ny nz"]:
    """Diffuse flux F = -D grad phi at cell centres, (..., 3, nx, ny, nz) for phi (..., nx, ny, nz): per
    axis the mean of the two face fluxes of the discrete operator (harmonic-mean D between cloud
    cells, the Marshak flux phi_c / 2 (exactly 2 D phi_c / (4 D + h)) on faces to clear air), so
    that F is the flux the solve itself balances. (A central difference across a cloud/clear-air
    face would take phi = 0 outside and overestimate the escaping flux several times in the surface
    cells, where reflected light comes from.)"""
    out = []
    phi_c = phi * cloud
    for axis, k in enumerate(_face_coeffs(D, cloud, spacing)):
        n, ax = D.shape[axis], axis - 3
        flux = k * spacing[axis] * _face_differences(phi_c, axis)  # -D dphi/dx on the faces
        out.append(0.5 * (flux.narrow(ax, 0, n) + flux.narrow(ax, 1, n)) * cloud)
    return torch.stack(out, -4)


def diffusion_source(
    extinction: Volume,
    sun_transmittance: Fields,
    spacing: Sequence[float],
    albedo: ScalarLike,
    mean_cosine: ScalarLike,
    max_iter: int = 400,
    tol: float = 1e-6,
    min_extinction: float | None = None,
    source_is_reduced: bool = False,
    direct: Fields | None = None,
    reference_spacing: Sequence[float] | None = None,
) -> tuple[Float[Tensor, "*rhs 4 nx ny nz"], dict]:
    """The orders >= 2 as a directional source (..., 4, nx, ny, nz), per unit sun irradiance (leading
    dims of ``sun_transmittance`` / ``direct``: several sources solved together): channel 0 is
    the isotropic part, channels 1-3 the vector albedo 3 g_m F / (4 pi), so that the radiance source
    towards the eye along a ray of direction r (from the eye) is

        J(r) = src[0] - src[1:4] . r        (clamp at 0; ``evaluate_directional``).

    The isotropic part is albedo / (4 pi) (phi + (1 - g_m) (T_reduced - T)): the diffuse light, and
    the first diffuse scattering of the light that the similarity scaling keeps in the beam after
    one or more forward-peak scatterings (T_reduced - T; the beam's unscattered part T is the exact
    first order, computed per ray elsewhere). ``direct`` is T (defaults to ``sun_transmittance``
    unless ``source_is_reduced``, where it must be given to include the term).

    ``reference_spacing`` (km, default ``spacing``): the voxel size that defines clear air (optical
    depth per voxel < 1e-3) and the floor of the transport coefficient (sigma_tr >= 0.03 / h, which
    caps D in thin cloud). The renderer passes the density grid's spacing, so that solving on a
    coarser grid (``ms_downsample``) changes the discretisation only, not these thresholds: with
    the coarse grid's own spacing the cumulus lost 12 % of its diffuse fluence through its thin edges
    (measured: total phi 0.880 of the fine-grid solve; 1.011 with the fine floor).

    Keeping the vector lets every ray-march sample use its own ray direction (no central-ray
    approximation for wide fields of view) from one solve.

    With ``source_is_reduced`` the ``sun_transmittance`` argument is taken as the already
    similarity-scaled incident light (used for sky light: sum over elements of E_l t_l^(1 - a g_m)).

    Returns (src, info): ``info`` is this solve's CG record (``cg_iterations``, ``cg_residual``,
    ``cg_converged``; see ``solve_diffusion``), which the renderer passes on in its result's info."""
    dt = extinction.dtype
    albedo = torch.as_tensor(albedo, dtype=dt, device=extinction.device)
    gm = torch.as_tensor(mean_cosine, dtype=dt, device=extinction.device)
    sigma = extinction.clamp_min(0.0)
    ref = tuple(spacing) if reference_spacing is None else tuple(reference_spacing)
    if min_extinction is None:
        # cells thinner than 1e-3 optical depth are clear air (phi = 0, Marshak faces around them);
        # D is capped at one that spreads light over ~10 voxels per unit time in thin cloud
        min_extinction = 1e-3 / min(ref)
    cloud = (sigma > min_extinction).to(dt).detach()
    sigma_tr = (sigma * (1 - albedo * gm)).clamp_min(0.03 / max(ref))
    D = 1.0 / (3.0 * sigma_tr)
    sigma_a = sigma * (1 - albedo) + 1e-6
    # similarity (delta-scaling with f = g_m): the forward-peaked part of each scattering stays in
    # the sun's beam, which is then attenuated by sigma_tr only; the diffuse source is the rest
    if source_is_reduced:  # the caller already applied the similarity scaling (sky light)
        reduced_beam = sun_transmittance
    else:
        reduced_beam = torch.exp((1 - albedo * gm) * torch.log(sun_transmittance.clamp_min(1e-30)))
    Q = albedo * (1 - gm) * sigma * reduced_beam
    b = Q * cloud
    info: dict = {}
    phi = solve_diffusion(D, sigma_a, b, spacing, cloud, max_iter, tol, info=info)
    flux = face_fluxes(D, phi, spacing, cloud)
    scale = albedo / (4 * math.pi)
    if direct is None and not source_is_reduced:
        direct = sun_transmittance
    iso = phi if direct is None else phi + (1 - gm) * (reduced_beam - direct).clamp_min(0.0) * cloud
    src = torch.cat([(scale * iso).unsqueeze(-4), scale * 3 * gm * flux], -4)
    return src, info


def evaluate_directional(src: Float[Tensor, "*batch 4"], ray_direction: Float[Tensor, "*#batch 3"]) -> Float[Tensor, "*batch"]:
    """J = src[..., 0] - src[..., 1:4] . r, clamped at 0, for per-sample sources (..., 4) and ray
    directions (..., 3) (unit, from the eye)."""
    return (src[..., 0] - (src[..., 1:4] * ray_direction).sum(-1)).clamp_min(0.0)
