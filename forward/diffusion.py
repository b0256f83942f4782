"""All orders >= 2 from a diffusion (P1) solve on the grid: the part of multiple scattering that the
paper's truncation at 3rd order leaves out in optically thick clouds.

Diffuse fluence phi (per unit sun irradiance) obeys

    -div(D grad phi) + sigma_a phi = Q - div(3 D Q1),      D = 1 / (3 sigma_tr)

with Q = albedo * sigma * T_sun (light scattered out of the sun's beam, km^-1), the forward-peaked part
of that source Q1 = g_m * Q * (-sun_direction) (g_m the phase function's mean cosine), sigma_a =
sigma (1 - albedo) and the transport coefficient sigma_tr = sigma (1 - albedo g_m) (similarity
relation). The grid's faces are absorbing (phi = 0 just outside), and D is capped where there is no
cloud, so light that reaches clear air leaves. The radiance source towards the camera (ray r) is then

    J_ms = albedo / (4 pi) * (phi - 3 g_m F . r),   F = -D grad phi + 3 D Q1,

clamped at 0. The linear system is symmetric positive definite and solved by Jacobi-preconditioned
conjugate gradients; gradients use the adjoint solve (one more CG solve), not unrolled iterations.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def _face_coeff(D: torch.Tensor, axis: int) -> torch.Tensor:
    """Harmonic mean of D across the faces along ``axis``, including the boundary faces (where the
    outside ghost value is 0 and the face coefficient is the cell's own D doubled: the distance to the
    ghost point at the face is half a cell)."""
    pad = [0, 0] * 3
    pad[2 * (2 - axis)] = 1
    pad[2 * (2 - axis) + 1] = 1
    Dp = F.pad(D, pad)  # zero outside
    a = Dp.narrow(axis, 0, D.shape[axis] + 1)
    b = Dp.narrow(axis, 1, D.shape[axis] + 1)
    interior = 2 * a * b / (a + b).clamp_min(1e-30)
    boundary = 2 * (a + b)  # one of a, b is 0 there
    is_boundary = torch.zeros(D.shape[axis] + 1, dtype=torch.bool, device=D.device)
    is_boundary[0] = is_boundary[-1] = True
    shape = [1, 1, 1]
    shape[axis] = -1
    return torch.where(is_boundary.reshape(shape), boundary, interior)


def apply_operator(D: torch.Tensor, sigma_a: torch.Tensor, phi: torch.Tensor, spacing) -> torch.Tensor:
    """(A phi) = -div(D grad phi) + sigma_a phi with phi = 0 outside the grid, on (nx, ny, nz)."""
    out = sigma_a * phi
    for axis in range(3):
        h = spacing[axis]
        Df = _face_coeff(D, axis)
        pad = [0, 0] * 3
        pad[2 * (2 - axis)] = 1
        pad[2 * (2 - axis) + 1] = 1
        pp = F.pad(phi, pad)
        grad = (pp.narrow(axis, 1, phi.shape[axis] + 1) - pp.narrow(axis, 0, phi.shape[axis] + 1)) / h
        flux = -Df * grad
        out = out + (flux.narrow(axis, 1, phi.shape[axis]) - flux.narrow(axis, 0, phi.shape[axis])) / h
    return out


def _diagonal(D: torch.Tensor, sigma_a: torch.Tensor, spacing) -> torch.Tensor:
    diag = sigma_a.clone()
    for axis in range(3):
        Df = _face_coeff(D, axis)
        diag = diag + (Df.narrow(axis, 1, D.shape[axis]) + Df.narrow(axis, 0, D.shape[axis])) / spacing[axis] ** 2
    return diag


def conjugate_gradient(D, sigma_a, b, spacing, max_iter=400, tol=1e-6):
    """Jacobi-preconditioned CG for A x = b; returns (x, iterations, relative residual)."""
    inv_diag = 1.0 / _diagonal(D, sigma_a, spacing)
    x = torch.zeros_like(b)
    r = b.clone()
    z = inv_diag * r
    p = z.clone()
    rz = (r * z).sum()
    b_norm = b.norm().clamp_min(1e-30)
    it = 0
    for it in range(1, max_iter + 1):
        Ap = apply_operator(D, sigma_a, p, spacing)
        alpha = rz / (p * Ap).sum().clamp_min(1e-30)
        x = x + alpha * p
        r = r - alpha * Ap
        if float(r.norm() / b_norm) < tol:
            break
        z = inv_diag * r
        rz_new = (r * z).sum()
        p = z + (rz_new / rz.clamp_min(1e-30)) * p
        rz = rz_new
    return x, it, float(r.norm() / b_norm)


class _Solve(torch.autograd.Function):
    @staticmethod
    def forward(ctx, D, sigma_a, b, spacing, max_iter, tol):
        with torch.no_grad():
            x, it, res = conjugate_gradient(D, sigma_a, b, spacing, max_iter, tol)
        ctx.save_for_backward(D, sigma_a, x)
        ctx.spacing, ctx.max_iter, ctx.tol = spacing, max_iter, tol
        ctx.mark_non_differentiable  # noqa: B018 (documentation: x is differentiable)
        _Solve.last_info = dict(cg_iterations=it, cg_residual=res)
        return x

    @staticmethod
    def backward(ctx, grad_x):
        D, sigma_a, x = ctx.saved_tensors
        with torch.no_grad():
            lam, _, _ = conjugate_gradient(D, sigma_a, grad_x, ctx.spacing, ctx.max_iter, ctx.tol)
        with torch.enable_grad():
            D_ = D.detach().requires_grad_(True)
            s_ = sigma_a.detach().requires_grad_(True)
            form = (lam * apply_operator(D_, s_, x.detach(), ctx.spacing)).sum()
            gD, gs = torch.autograd.grad(form, (D_, s_))
        return -gD, -gs, lam, None, None, None


_Solve.last_info = {}


def solve_diffusion(D, sigma_a, b, spacing, max_iter=400, tol=1e-6):
    """x = A^-1 b, differentiable in D, sigma_a and b through the adjoint."""
    return _Solve.apply(D, sigma_a, b, tuple(spacing), max_iter, tol)


def diffusion_multiple_scattering(
    extinction: torch.Tensor,
    sun_transmittance: torch.Tensor,
    spacing,
    sun_direction: torch.Tensor,
    view_direction: torch.Tensor,
    albedo,
    mean_cosine,
    max_iter: int = 400,
    tol: float = 1e-6,
    min_extinction: float | None = None,
) -> tuple[torch.Tensor, dict]:
    """J_ms (nx, ny, nz): source of all orders >= 2 towards the camera, per unit sun irradiance."""
    dt = extinction.dtype
    albedo = torch.as_tensor(albedo, dtype=dt, device=extinction.device)
    gm = torch.as_tensor(mean_cosine, dtype=dt, device=extinction.device)
    sigma = extinction.clamp_min(0.0)
    if min_extinction is None:
        # clear air: cap D at a diffusion length of a few voxels so light leaves towards the faces
        min_extinction = 0.3 / max(spacing)
    sigma_tr = (sigma * (1 - albedo * gm)).clamp_min(min_extinction)
    D = 1.0 / (3.0 * sigma_tr)
    sigma_a = sigma * (1 - albedo) + 1e-6
    Q = albedo * sigma * sun_transmittance
    prop = -sun_direction / sun_direction.norm()
    # -div(3 D Q1) with Q1 = gm Q prop, at faces
    b = Q.clone()
    V = 3.0 * D * gm * Q
    for axis in range(3):
        pad = [0, 0] * 3
        pad[2 * (2 - axis)] = 1
        pad[2 * (2 - axis) + 1] = 1
        Vp = F.pad(V * prop[axis], pad)
        face = 0.5 * (Vp.narrow(axis, 0, V.shape[axis] + 1) + Vp.narrow(axis, 1, V.shape[axis] + 1))
        b = b - (face.narrow(axis, 1, V.shape[axis]) - face.narrow(axis, 0, V.shape[axis])) / spacing[axis]
    phi = solve_diffusion(D, sigma_a, b, spacing, max_iter, tol)
    # flux F = -D grad phi + 3 D Q1 (central differences at cells)
    r = view_direction / view_direction.norm()
    f_dot_r = 0
    for axis in range(3):
        pad = [0, 0] * 3
        pad[2 * (2 - axis)] = 1
        pad[2 * (2 - axis) + 1] = 1
        pp = F.pad(phi, pad)
        grad = (pp.narrow(axis, 2, phi.shape[axis]) - pp.narrow(axis, 0, phi.shape[axis])) / (2 * spacing[axis])
        f_dot_r = f_dot_r + (-D * grad + V * prop[axis]) * r[axis]
    J = albedo / (4 * math.pi) * (phi - 3 * gm * f_dot_r)
    return J.clamp_min(0.0), dict(_Solve.last_info)
