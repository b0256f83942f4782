"""Metaball (soft-object) density fields, the paper's section 4.

Each ball has a centre ``c`` (km), radius ``R`` (km) and density ``d`` at its centre; the field is
``rho(x) = sum_b d_b f(|x - c_b|^2 / R_b^2)`` with the degree-6 soft-object kernel of Wyvill, McPheeters
& Wyvill (1986), the one used by the paper's reference [21] (Nishita & Nakamae 1994, "A method for
displaying metaballs by using Bezier clipping"):

    f(q) = 1 - (4/9) q^3 + (17/9) q^2 - (22/9) q,   q = r^2 / R^2 <= 1;   f = 0 beyond R.

It is a polynomial of degree 6 in r but of degree 3 in r^2, so it needs no square root; f(0) = 1,
f(1) = 0 and f'(1) = 0, so the field and its gradient are continuous at the ball's edge, and
f(1/4) = 1/2 (half density at half radius). Along a ray, r^2 is quadratic in the ray parameter, so
each ball's density on the ray is a degree-6 polynomial: that is what the paper's Bezier clipping
exploits, and what ``metaball_optical_depth`` integrates exactly.
"""

from __future__ import annotations

import math
from typing import Any, cast

import torch

from forward.grid import GridSpec, Shape3, Vec3
from forward.safe import safe_sqrt
from forward.types import Bool, Float, Points, Rays, Tensor, Volume

#: ball centres (km), radii (km) and centre densities: (B, 3), (B,), (B,)
Centres = Float[Tensor, "B 3"]
PerBall = Float[Tensor, " B"]

# f(q) = sum_k KERNEL_COEFFS[k] q^k
KERNEL_COEFFS = (1.0, -22.0 / 9.0, 17.0 / 9.0, -4.0 / 9.0)


def wyvill_kernel(q: Float[Tensor, "*batch"]) -> Float[Tensor, "*batch"]:
    """Soft-object kernel of q = r^2 / R^2 (dimensionless, any shape), 0 for q >= 1."""
    qc = torch.clamp(q, 0.0, 1.0)
    value = 1.0 + qc * (-22.0 / 9.0 + qc * (17.0 / 9.0 - 4.0 / 9.0 * qc))
    return torch.where(q < 1.0, value, torch.zeros_like(value))


def _check_balls(centres: torch.Tensor, radii: torch.Tensor, densities: torch.Tensor) -> None:
    if centres.dim() != 2 or centres.shape[-1] != 3:
        raise ValueError(f"metaball centres must have shape (B, 3), got {tuple(centres.shape)}")
    if radii.shape != centres.shape[:1] or densities.shape != centres.shape[:1]:
        raise ValueError(
            f"metaball radii {tuple(radii.shape)} and densities {tuple(densities.shape)} must have shape ({centres.shape[0]},)"
        )


def metaball_density(points: Points, centres: Centres, radii: PerBall, densities: PerBall) -> Float[Tensor, "*batch"]:
    """Dense evaluation of the field at points (..., 3) -> (...). Memory O(points x balls): use it for
    few points (tests, Monte Carlo); ``voxelize_metaballs`` is the memory-safe path for grids."""
    _check_balls(centres, radii, densities)
    d2 = ((points[..., None, :] - centres) ** 2).sum(-1)
    return (densities * wyvill_kernel(d2 / radii**2)).sum(-1)


def metaball_bounds(centres: Centres, radii: PerBall) -> tuple[list[float], list[float]]:
    """Axis-aligned box (km) holding every ball's support."""
    c, r = centres.detach(), radii.detach()[:, None]
    return (c - r).min(0).values.tolist(), (c + r).max(0).values.tolist()


def grid_spec_for_metaballs(
    centres: Centres, radii: PerBall, resolution: int = 96, margin_voxels: float = 1.0
) -> GridSpec:
    """Grid of cubic voxels over the balls' support: ``resolution`` voxels along the longest axis,
    plus ``margin_voxels`` of empty space on each side."""
    lo, hi = metaball_bounds(centres, radii)
    extent = max(h - l for l, h in zip(lo, hi, strict=True))
    h = extent / max(resolution - 2 * margin_voxels, 1)
    shape = tuple(max(int(math.ceil((b - a) / h + 2 * margin_voxels)), 1) for a, b in zip(lo, hi, strict=True))
    mid = [(a + b) / 2 for a, b in zip(lo, hi, strict=True)]
    lower = tuple(m - n * h / 2 for m, n in zip(mid, shape, strict=True))
    upper = tuple(m + n * h / 2 for m, n in zip(mid, shape, strict=True))
    return GridSpec(cast(Vec3, lower), cast(Vec3, upper), cast(Shape3, shape))


def voxelize_metaballs(
    centres: Centres,
    radii: PerBall,
    densities: PerBall,
    spec: GridSpec,
    max_elements: int = 4_000_000,
) -> Volume:
    """Density at every voxel centre, shape ``spec.shape``; differentiable in all ball parameters.

    Only voxels inside each ball's bounding box are touched: balls are grouped by box size, each group
    evaluated on its boxes in chunks of at most ``max_elements`` samples and scattered with
    ``index_add``, so memory is O(voxels + chunk), never O(balls x voxels).
    """
    _check_balls(centres, radii, densities)
    device, dtype = centres.device, centres.dtype
    from forward.budget import check_memory

    itemsize = torch.finfo(dtype).bits // 8
    check_memory(spec.num_voxels * itemsize * 6.0 + max_elements * itemsize * 12.0,
                 f"voxelising the metaballs on {spec.shape[0]}x{spec.shape[1]}x{spec.shape[2]} voxels",
                 "lower density.resolution")
    nx, ny, nz = spec.shape
    lo = torch.tensor(spec.lower, dtype=dtype, device=device)
    h = torch.tensor(spec.spacing, dtype=dtype, device=device)
    shape_t = torch.tensor(spec.shape, device=device)
    out = torch.zeros(spec.num_voxels, dtype=dtype, device=device)
    if centres.shape[0] == 0:
        return out.reshape(spec.shape)

    c, r = centres.detach(), radii.detach()[:, None]
    first = torch.floor((c - r - lo) / h - 0.5).long().clamp_min(0)  # (B, 3)
    last = torch.ceil((c + r - lo) / h - 0.5).long()
    last = torch.minimum(last, shape_t - 1)
    size = (last - first + 1).clamp_min(0)  # (B, 3)
    box = size.max(1).values  # (B,)
    inside = box > 0
    # group by box edge rounded up to a multiple of 4 voxels
    edge = ((box + 3) // 4) * 4
    strides = (ny * nz, nz, 1)
    for k in torch.unique(edge[inside]).tolist():
        members = torch.nonzero(inside & (edge == k)).flatten()
        offs = torch.arange(k, device=device)
        per_chunk = max(1, max_elements // (k**3))
        for start in range(0, members.numel(), per_chunk):
            ids = members[start : start + per_chunk]
            # separable: per axis, the voxel indices, their validity and squared distances (b, k)
            # a number before the first axis, a tensor (b, k, k, k) after it
            q: Any = 0.0
            flat: Any = 0
            valid: Any = True
            for axis in range(3):
                idx = first[ids, axis][:, None] + offs  # (b, k)
                ok = idx <= last[ids, axis][:, None]
                idx = torch.minimum(idx, shape_t[axis] - 1)
                pos = lo[axis] + (idx.to(dtype) + 0.5) * h[axis]
                d2 = (pos - centres[ids, axis][:, None]) ** 2
                view = [-1, 1, 1, 1]
                view[axis + 1] = k
                q = q + d2.reshape(view)
                flat = flat + (idx * strides[axis]).reshape(view)
                valid = valid & ok.reshape(view)
            val = densities[ids].reshape(-1, 1, 1, 1) * wyvill_kernel(q / radii[ids].reshape(-1, 1, 1, 1) ** 2)
            val = torch.where(valid, val, torch.zeros_like(val))
            out = out.index_add(0, flat.reshape(-1), val.reshape(-1))
    return out.reshape(spec.shape)


def ray_ball_intervals(origins: Rays, directions: Rays, centres: Centres,
                       radii: PerBall) -> tuple[Float[Tensor, "R B"], Float[Tensor, "R B"], Bool[Tensor, "R B"]]:
    """Entry and exit ray parameters (km) of each ray with each ball.

    Args: origins, directions (R, 3) with unit directions; centres (B, 3); radii (B,).
    Returns: (t_in, t_out, hit), each (R, B); t_in/t_out are only meaningful where hit.
    """
    oc = origins[:, None, :] - centres[None]  # (R, B, 3)
    b = (oc * directions[:, None, :]).sum(-1)
    c = (oc * oc).sum(-1) - radii[None] ** 2
    disc = b * b - c
    hit = disc > 0
    root = safe_sqrt(disc)
    return -b - root, -b + root, hit


def ray_metaball_hull(origins: Rays, directions: Rays, centres: Centres, radii: PerBall,
                      chunk: int = 8192) -> tuple[Float[Tensor, " R"], Float[Tensor, " R"]]:
    """Per ray, the smallest interval [t_near, t_far] (km, t >= 0) holding every ball it crosses, used to
    skip empty space, as (t_near, t_far), each (R,) for rays (R, 3). Rays that miss every ball get
    t_near = t_far = 0. No gradient (the field vanishes
    at the interval ends, so the bounds carry none)."""
    R = origins.shape[0]
    out_near = torch.zeros(R, dtype=origins.dtype, device=origins.device)
    out_far = torch.zeros(R, dtype=origins.dtype, device=origins.device)
    with torch.no_grad():
        if centres.shape[0] == 0 or R == 0:
            return out_near, out_far
        # pre-test against the box around all balls: only rays that enter it are tested ball by ball
        lo = (centres - radii[:, None]).min(0).values
        hi = (centres + radii[:, None]).max(0).values
        safe = torch.where(directions.abs() > 1e-12, directions, torch.full_like(directions, 1e-12))
        t0, t1 = (lo - origins) / safe, (hi - origins) / safe
        enter = torch.minimum(t0, t1).max(1).values
        leave = torch.maximum(t0, t1).min(1).values
        rays = torch.nonzero((leave >= enter) & (leave > 0)).squeeze(1)
        for s in range(0, rays.shape[0], chunk):
            idx = rays[s : s + chunk]
            t_in, t_out, hit = ray_ball_intervals(origins[idx], directions[idx], centres, radii)
            hit = hit & (t_out > 0)
            big = torch.finfo(t_in.dtype).max
            near = torch.where(hit, t_in.clamp_min(0), torch.full_like(t_in, big)).min(1).values
            far = torch.where(hit, t_out, torch.zeros_like(t_out)).max(1).values
            any_hit = hit.any(1)
            out_near[idx] = torch.where(any_hit, near, torch.zeros_like(near))
            out_far[idx] = torch.where(any_hit, far, torch.zeros_like(far))
    return out_near, out_far


def _kernel_antiderivative(u: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """integral_0^u f(s^2 + m) ds for the soft-object kernel (f as polynomial in q = s^2 + m)."""
    a0, a1, a2, a3 = KERNEL_COEFFS
    # f(s^2+m) = sum_j b_j s^(2j); expand (s^2+m)^k with binomials
    b0 = a0 + a1 * m + a2 * m**2 + a3 * m**3
    b1 = a1 + 2 * a2 * m + 3 * a3 * m**2
    b2 = a2 + 3 * a3 * m
    b3 = a3
    u2 = u * u
    return u * (b0 + u2 * (b1 / 3.0 + u2 * (b2 / 5.0 + u2 * b3 / 7.0)))


def metaball_optical_depth(
    origins: Rays,
    directions: Rays,
    centres: Centres,
    radii: PerBall,
    densities: PerBall,
    t_min: float | Float[Tensor, ""] | Float[Tensor, " R"] = 0.0,
    t_max: float | Float[Tensor, ""] | Float[Tensor, " R"] = float("inf"),
) -> Float[Tensor, " R"]:
    """Exact integral of the metaball density along rays, from t_min to t_max (km x density).

    With q(t) = (t - t_c)^2 / R^2 + m along the ray, each ball's density is the degree-6 polynomial
    d f(q(t)); its antiderivative is closed-form. Multiply by the extinction scale for optical depth.

    Args: origins, directions (R, 3) (unit directions); balls (B, 3), (B,), (B,); t_min, t_max scalars
    or (R,). Returns (R,).
    """
    _check_balls(centres, radii, densities)
    oc = origins[:, None, :] - centres[None]
    t_c = -(oc * directions[:, None, :]).sum(-1)  # (R, B) closest approach
    m = ((oc * oc).sum(-1) - t_c**2) / radii**2  # (R, B) q at closest approach
    half = safe_sqrt(1.0 - m)  # half chord in units of R
    t_lo = torch.as_tensor(t_min, dtype=origins.dtype, device=origins.device)
    t_hi = torch.as_tensor(t_max, dtype=origins.dtype, device=origins.device)
    t_lo = t_lo.reshape(-1, 1) if t_lo.dim() else t_lo
    t_hi = t_hi.reshape(-1, 1) if t_hi.dim() else t_hi
    u_lo = torch.maximum((t_lo - t_c) / radii, -half)
    u_hi = torch.minimum(torch.clamp((t_hi - t_c) / radii, max=1e30), half)
    u_hi = torch.maximum(u_hi, u_lo)
    integral = radii * (_kernel_antiderivative(u_hi, m) - _kernel_antiderivative(u_lo, m))
    return (densities * torch.where(m < 1.0, integral, torch.zeros_like(integral))).sum(-1)
