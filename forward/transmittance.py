"""Optical depth from every voxel towards a direction (the sun, a sky element), in O(voxels).

The paper stores at each voxel the attenuation towards the sun and, for sky light, towards K/2 sky
directions along the grid's principal and diagonal axes (section 3.5, the t / t_d trick). We compute
all of them with one **sheared slice sweep** (shear-warp):

1. Choose the sweep axis with the largest |d_a| / h_a (so one slice step moves a ray by at most one
   voxel sideways) and order the slices from the light outwards. A step of one slice away from the
   light is a move of t = h_a / |d_a| km along the ray and a lateral shift of s (2,) voxels.
2. Follow a family of parallel **rays** instead of the voxel centres: ray m crosses slice k at the
   lateral position m - k s, so in slice k the rays sit on the voxel lattice offset by the fraction
   f_k of k s. Sample the extinction on the rays, one lookup per ray and slice (Catmull-Rom along
   each lateral axis, zero beyond the grid; at f = 0 exactly the voxel values), and accumulate each
   ray's optical depth with the trapezoid rule from slice to slice. From one slice's window of rays
   to the next is a **whole-voxel** shift, so no optical depth is ever re-interpolated and there is
   no numerical diffusion.
3. Once per slice, take the rays' optical depth back to the voxel centres (lateral offset f_k, one
   Catmull-Rom lookup per voxel), clamped at >= 0.

The former method re-interpolated the previous slice's optical depth bilinearly at every step; that
diffusion biased the optical depth upwards below convex kinks (cloud tops). Catmull-Rom is used in
both lookups because it was the most accurate variant measured, reproduces linear profiles,
preserves the integral of a step (slab faces), and is C1 across the whole-voxel wraps of f_k: with
linear lookups the optical depth has a kink in the direction wherever some k s crosses a whole
voxel, which happens for many directions (including the one of the gradient check). The extinction
it samples agrees with the trilinear field of ``forward.grid.sample_grid`` at voxel centres and
differs from it by O(h^2) in between (by up to 7 % of a jump next to a sharp edge).

Along axes and diagonals of cubic voxels s is a whole number of voxels, every f_k is 0 and the
result is the trapezoid rule along the exact ray through the voxel centres (exact for uniform
extinction; without a direction gradient that case skips the interpolations). The first slice's
centres take half a slice at constant extinction to the grid face; beyond the grid the optical depth
gains nothing. Cost: O(voxels) time and memory, all tensor operations, differentiable in the
extinction and in the direction (through t and the fractions f_k).

Measured (``experiments/transmittance_accuracy.py`` -> ``docs/data/transmittance_accuracy.csv``,
float64, cubic voxels; the former bilinear sweep in brackets):

* uniform slab tau = 2 over 1 km, h = 1/16 km: mean |error| of tau at the slab's voxel centres vs
  the exact integral of the trilinear field 0.36 % (6.3 %) with the sun 60 deg from zenith and
  0.45 % (10.7 %) at 75 deg, unbiased (the former one was biased high); the largest error, 9-13 %,
  is at the top voxel, where tau is smallest. First-order reflected radiance of the rendered slab
  vs the analytic plane-parallel solution: -0.10 % (-5.1 %) at 60 deg, -0.19 % (-15.6 %) at 75 deg;
  with h = 1/32 at 60 deg: -0.003 % (-2.6 %). (The exact voxel-centre tau itself renders -0.27 % /
  -0.89 %, the ray marcher's own interpolation of tau between the centres, which the sampled
  Catmull-Rom field partly cancels.)
* two metaballs (tests/test_transmittance.py), oblique sun, mean relative error vs the exact
  polynomial integral at 24 / 48 / 96 voxels across: 0.79 / 0.16 / 0.037 % (4.7 / 2.2 / 1.1 %):
  second order, and below the 1.5 / 0.35 % of the exact integral of the trilinear voxel field.
* time, one thread, float32, direction (0.3, 0.2, 0.9), median of 5 on 2 shared, busy cores:
  forward 0.04 s at 96^3 and 0.10 s at 128^3 (0.06 / 0.13 s), forward + backward 0.10 / 0.30 s
  (0.30 / 0.80 s); the 26 sky-element directions (axes and diagonals) at 128^3: 0.63 s (1.95 s).
  Peak extra memory at 128^3: about 8 (forward) / 20 (forward + backward) grid-sized arrays, about
  twice the former sweep's.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from forward.grid import GridSpec
from forward.types import Vector3, Volume


def _shifted(x: torch.Tensor, d1: int, d2: int) -> torch.Tensor:
    """``y[i, j] = x[i + d1, j + d2]`` for a 2-D ``x``, zero where that falls outside (|d| <= 1)."""
    if d1 == 0 and d2 == 0:
        return x
    a, b = x.shape
    p = F.pad(x, (1, 1, 1, 1))
    return p[1 + d1 : 1 + d1 + a, 1 + d2 : 1 + d2 + b]


def _catmull_rom(f: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Catmull-Rom weights of the taps at -1, 0, 1, 2 for a point at fraction ``f`` past tap 0
    (exactly (0, 1, 0, 0) at f = 0 and (0, 0, 1, 0) at f = 1)."""
    f2 = f * f
    f3 = f2 * f
    return (0.5 * (-f3 + 2.0 * f2 - f), 0.5 * (3.0 * f3 - 5.0 * f2) + 1.0,
            0.5 * (-3.0 * f3 + 4.0 * f2 + f), 0.5 * (f3 - f2))


def _interp_axis(x: torch.Tensor, dim: int, f: torch.Tensor, m: int, cubic: bool) -> torch.Tensor:
    """Along ``dim`` of ``x``, the values at ``j + f`` for j = 0 .. m - 1, where tap 0 of the result is
    element 1 of ``x`` (which needs m + 3 elements, element 0 being the cubic's extra tap before).
    ``f`` (n, 1, 1) per slice; linear (2 taps) or Catmull-Rom (4 taps)."""
    tap = [x.narrow(dim, q, m) for q in range(4 if cubic else 3)]
    if not cubic:
        return (1.0 - f) * tap[1] + f * tap[2]
    w = _catmull_rom(f)
    return w[0] * tap[0] + w[1] * tap[1] + w[2] * tap[2] + w[3] * tap[3]


def _sheared_sweep(extinction: torch.Tensor, spec: GridSpec, direction: torch.Tensor | tuple,
                   sample_cubic: bool = True, back_cubic: bool = True) -> torch.Tensor:
    """The sheared slice sweep of the module docstring. ``sample_cubic`` / ``back_cubic`` choose
    Catmull-Rom (True) or linear (False) lateral interpolation for sampling the extinction on the rays
    and for taking the rays' optical depth back to the voxel centres (the linear options are kept for
    ``experiments/transmittance_accuracy.py``)."""
    d = torch.as_tensor(direction, dtype=extinction.dtype, device=extinction.device)
    d = d / d.norm()
    h = spec.spacing
    dv = [float(x) for x in d.detach().cpu()]
    steps = [abs(dv[a]) / h[a] for a in range(3)]
    axis = max(range(3), key=lambda a: steps[a])
    if steps[axis] == 0.0:
        raise ValueError(f"direction {dv} has no component along any axis")
    others = [a for a in range(3) if a != axis]
    perm = [axis] + others
    sigma = extinction.permute(*perm)
    n, a, b = sigma.shape
    dev, dt = sigma.device, sigma.dtype
    towards_high = dv[axis] > 0  # then the last slice is the one nearest the light
    # one slice away from the light is a move of t km along the direction and of s voxels sideways
    t = h[axis] / d[axis].abs()
    s = torch.stack([d[others[0]] * t / h[others[0]], d[others[1]] * t / h[others[1]]])
    tol = max(1e-9, 100.0 * torch.finfo(dt).eps)
    s_values = [float(v) for v in s.detach().cpu()]
    whole = [abs(v - round(v)) < tol for v in s_values]
    # snap whole-voxel shifts (axes, diagonals) to exact integers, keeping the gradient
    s = torch.stack([s[q] + (round(s_values[q]) - s[q]).detach() if whole[q] else s[q] for q in range(2)])
    exact = all(whole) and not d.requires_grad

    # With k the slice's distance (in slices) from the light's slice, ray m crosses slice k at lateral
    # position m - k s. Slice k's window holds the a + 3 (b + 3) rays m = off_k - 1 ... off_k + a + 1,
    # at positions w - 1 - f_k for window index w = 0 .. a + 2.
    k = torch.arange(n, device=dev, dtype=dt)
    if towards_high:
        k = (n - 1) - k
    ks = k[:, None] * s[None, :]  # (n, 2), per slice in storage order
    off = torch.floor(ks.detach())
    frac = ks - off  # (n, 2) in [0, 1), with the gradient of k s
    f1, f2 = frac[:, 0, None, None], frac[:, 1, None, None]
    if exact:
        samples = F.pad(sigma, (1, 2, 1, 2))  # ray w on voxel w - 1
    else:
        # ray w lies 1 - f past voxel w - 2; padded element q is voxel q - 3
        padded = F.pad(sigma, (3, 3, 3, 3))
        rows = _interp_axis(padded, 1, 1.0 - f1, a + 3, sample_cubic)
        del padded
        samples = _interp_axis(rows, 2, 1.0 - f2, b + 3, sample_cubic)  # (n, a + 3, b + 3)
        del rows
    # half a slice's trapezoid weight times the extinction on the rays, per slice (unbind: one
    # backward node for all slices, not a full-size gradient per indexed slice)
    half = ((0.5 * t) * samples).unbind(0)
    del samples

    # trapezoid along every ray, slice by slice from the light: T_k = shift(T_{k-1} + half_{k-1}) +
    # half_k, with T = half at the first slice (half a slice at constant extinction to the face)
    order = list(range(n - 1, -1, -1)) if towards_high else list(range(n))
    offsets = off.long().tolist()
    tau_rays: list[torch.Tensor] = []
    acc = None  # T + half of the previous slice
    for i, j in enumerate(order):
        if acc is None:
            ray_tau = half[j]
        else:
            p = order[i - 1]
            ray_tau = _shifted(acc, offsets[j][0] - offsets[p][0], offsets[j][1] - offsets[p][1]) + half[j]
        acc = ray_tau + half[j]
        tau_rays.append(ray_tau)
    del acc, half
    if towards_high:
        tau_rays.reverse()
    rays = torch.stack(tau_rays, 0)  # optical depth on the rays, (n, a + 3, b + 3), storage order
    del tau_rays

    # back to the voxel centres: voxel j of slice k lies f_k past ray j + 1 of the window
    if exact:
        tau = rays[:, 1 : a + 1, 1 : b + 1]
    else:
        rows = _interp_axis(rays, 1, f1, a, back_cubic)
        del rays
        tau = _interp_axis(rows, 2, f2, b, back_cubic).clamp_min(0.0)
    inverse = [perm.index(q) for q in range(3)]
    return tau.permute(*inverse).contiguous()


def optical_depth_towards(extinction: Volume, spec: GridSpec,
                          direction: Vector3 | tuple[float, float, float]) -> Volume:
    """Optical depth (dimensionless) from each voxel centre to the grid boundary along ``direction``.

    Differentiable in ``extinction`` and in ``direction`` (through the lateral shift and the segment
    length). See the module docstring for the method and its accuracy.

    Args:
        extinction: (nx, ny, nz) extinction coefficient at voxel centres, km^-1.
        spec: the grid geometry (km).
        direction: vector (3,) pointing from the voxel towards the light (e.g. the sun), a tensor or
            a tuple; normalised here.
    Returns:
        (nx, ny, nz) optical depth; transmittance is ``exp(-result)``.
    """
    return _sheared_sweep(extinction, spec, direction)


def sun_transmittance(extinction: Volume, spec: GridSpec, sun_direction: Vector3) -> Volume:
    """Transmittance exp(-tau) from each voxel centre towards the sun inside the cloud grid, (nx, ny, nz)."""
    return torch.exp(-optical_depth_towards(extinction, spec, sun_direction))
