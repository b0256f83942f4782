"""Single scattering of sunlight along the camera rays, exact at any voxel optical depth.

The density grid is a trilinear field. Where a voxel is optically thick (sigma h >~ 0.3) two
approximations of the plain ray march fail (measured: reflected single scattering of a tau-20 slab
on 16 cells 19.5 % low, docs/rendering.md):

1. the sun optical depth interpolated trilinearly from the voxel centres is linear across a cell,
   but across the density ramp of a cloud surface it is quadratic, so sunlight is over-attenuated
   exactly where single scattering happens;
2. a segment's source is taken at its midpoint, while exp(-tau_sun) changes by a large factor
   across one segment.

What this module does instead (``render.first_order = "exact"``, the default):

* **Exact line integrals** of the trilinear field: along a straight line the field is a cubic
  polynomial between the points where the line crosses a plane of voxel centres, so splitting the
  line at those crossings and using 2-point Gauss-Legendre on every piece integrates it exactly
  (``line_integral``). Used for the optical thickness of camera-ray segments in thick voxels.
* **The sun optical depth at a point** ``p`` as ``integral of sigma from p over the first L km
  towards the sun`` (exact) ``+ tau_grid(p + L s)`` (interpolated): the interpolation error moves
  to a point L = ``sun_near_voxels`` voxels further towards the sun, which outside the cloud is 0 and
  inside has the near part's attenuation in front of it (``sun_optical_depth``).
* **The segment integral in closed form**: along a segment, with u the camera optical depth from
  the segment's start (0 .. dtau) and tau_sun linear in u between its exact end values tau0, tau1,

      integral exp(-u) exp(-tau_sun(u)) du = exp(-tau0) dtau (1 - exp(-x)) / x,  x = dtau + tau1 - tau0,

  which is exact for any plane-parallel medium (there tau_sun / u = mu / mu0 is constant) whatever
  its vertical profile, and second order in the segment length elsewhere.

Only the points and segments where it matters are refined: those whose camera + (interpolated) sun
optical depth is within ``RELATIVE_TAU`` of the smallest along the same ray (so transmission through
a thick slab, where every point is dim but some are the brightest there are, is refined too) and
that are in optically thick structure (the extinction's range over the 3x3x3 neighbourhood x the
largest voxel edge above ``THICK``); elsewhere the interpolated values are used as before.
Everything is differentiable (extinction, sun direction) and runs on the tensors' device.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from forward.grid import GridSpec, sample_grid
from forward.raymarch import PerSegment, RaySamples, optical_depth_before
from forward.types import Float, Rays, Tensor, Vector3, Volume

RELATIVE_TAU = 12.0
THICK = 0.05

_GAUSS = 0.5 / math.sqrt(3.0)  # 2-point Gauss-Legendre nodes at mid -+ len / (2 sqrt 3)


def _centre_plane_crossings(start: torch.Tensor, direction: torch.Tensor, length: torch.Tensor,
                            spec: GridSpec) -> torch.Tensor:
    """Parameters t in [0, length] where the lines start + t direction cross a plane of voxel
    centres, padded with ``length``; (N, M) unsorted. ``direction`` (N, 3) or (3,), ``length`` (N,)."""
    N = start.shape[0]
    direction = direction.expand(N, 3)
    out = []
    for a in range(3):
        h, lo = spec.spacing[a], spec.lower[a]
        rate = direction[:, a] / h  # voxel-centre index units per km
        u0 = (start[:, a] - lo) / h - 0.5
        with torch.no_grad():
            span = (rate.abs() * length).max() if N else torch.zeros(())
            m = int(math.ceil(float(span))) + 1 if float(span) > 0 else 0
        if m == 0:
            continue
        j = torch.arange(m, device=start.device, dtype=start.dtype)
        with torch.no_grad():
            positive = rate > 0
            first = torch.where(positive, torch.floor(u0) + 1.0, torch.ceil(u0) - 1.0)
        step = torch.where(positive, torch.ones_like(rate), -torch.ones_like(rate))
        k = first[:, None] + step[:, None] * j[None, :]  # (N, m) centre indices in the direction of travel
        moving = rate.abs() > 1e-12
        safe_rate = torch.where(moving, rate, torch.ones_like(rate))
        t = (k - u0[:, None]) / safe_rate[:, None]
        valid = moving[:, None] & (t > 0) & (t < length[:, None])
        out.append(torch.where(valid, t, length[:, None].expand_as(t)))
    if not out:
        return length[:, None].clone()
    return torch.cat(out, 1)


def line_integral(values: Volume, spec: GridSpec, start: Float[Tensor, "N 3"],
                  direction: Float[Tensor, "N 3"] | Vector3, length: Float[Tensor, " N"]) -> Float[Tensor, " N"]:
    """Exact integral of the trilinear field of ``values`` (zero outside the grid, as
    ``forward.grid.sample_grid``) along straight segments.

    Args:
        values: (nx, ny, nz) voxel values (e.g. extinction, km^-1).
        spec: the grid.
        start: (N, 3) segment starts (km).
        direction: (N, 3) or (3,) unit directions.
        length: (N,) segment lengths (km), >= 0.
    Returns:
        (N,) integrals (value x km; an optical depth for extinction). Differentiable in ``values``,
        ``start``, ``direction`` and ``length``.
    """
    N = start.shape[0]
    if N == 0:
        return start.new_zeros(0)
    cross = _centre_plane_crossings(start, direction, length, spec)
    t = torch.cat([torch.zeros_like(length)[:, None], cross, length[:, None]], 1)
    t, _ = torch.sort(t, dim=1)
    a, b = t[:, :-1], t[:, 1:]
    half = 0.5 * (b - a)
    mid = 0.5 * (a + b)
    nodes = torch.stack([mid - 2.0 * _GAUSS * half, mid + 2.0 * _GAUSS * half], -1).reshape(N, -1)  # (N, 2P)
    # straight into grid_sample's normalised (z, y, x) coordinates: one multiply-add per node
    lo = torch.tensor(spec.lower, dtype=start.dtype, device=start.device)
    scale = 2.0 / (torch.tensor(spec.upper, dtype=start.dtype, device=start.device) - lo)
    s_n = ((start - lo) * scale - 1.0).flip(-1)
    d_n = (direction.expand(N, 3) * scale).flip(-1)
    coords = torch.addcmul(s_n[:, None, :], nodes[..., None], d_n[:, None, :])  # (N, 2P, 3)
    vol = values[None, None].to(start.dtype)
    sigma = F.grid_sample(vol, coords[None, None], mode="bilinear", padding_mode="zeros", align_corners=False)
    sigma = sigma.reshape(N, -1, 2)
    return (half * sigma.sum(-1)).sum(-1)


def sun_optical_depth(points: Float[Tensor, "N 3"], extinction: Volume, tau_grid: Volume, spec: GridSpec,
                      sun_dir: Vector3, near_km: float) -> Float[Tensor, " N"]:
    """Optical depth (N,) from ``points`` (N, 3) towards the sun (``sun_dir`` (3,), unit): the exact
    integral of ``extinction`` (nx, ny, nz) km^-1 over the first ``near_km`` km plus the per-voxel
    optical depth ``tau_grid`` (nx, ny, nz) interpolated at the far end (border-clamped inside the
    grid, 0 outside it: a ray that has left the box meets nothing)."""
    N = points.shape[0]
    if N == 0:
        return points.new_zeros(0)
    length = torch.full((N,), float(near_km), dtype=points.dtype, device=points.device)
    near = line_integral(extinction, spec, points, sun_dir, length)
    far_points = points + near_km * sun_dir
    lo = torch.tensor(spec.lower, dtype=points.dtype, device=points.device)
    hi = torch.tensor(spec.upper, dtype=points.dtype, device=points.device)
    inside = ((far_points >= lo) & (far_points <= hi)).all(-1)
    far = sample_grid(tau_grid, spec, far_points, padding="border")
    return near + torch.where(inside, far, torch.zeros_like(far))


def neighbourhood_range(extinction: Volume) -> Volume:
    """Largest minus smallest extinction in each voxel's 3x3x3 neighbourhood (zero outside the
    grid; no gradient), (nx, ny, nz): where it is 0 the field is locally constant and the plain
    march is already exact."""
    with torch.no_grad():
        x = extinction[None, None]
        hi = F.max_pool3d(x, 3, stride=1, padding=1)
        lo = -F.max_pool3d(F.pad(-x, (1, 1, 1, 1, 1, 1), value=0.0), 3, stride=1)
        return (hi - lo)[0, 0]


def one_minus_exp_over(x: Float[Tensor, "*batch"]) -> Float[Tensor, "*batch"]:
    """(1 - exp(-x)) / x elementwise, finite and smooth through x = 0 (-> 1 - x / 2), for any real x."""
    small = x.abs() < 1e-6
    safe = torch.where(small, torch.ones_like(x), x)
    return torch.where(small, 1.0 - 0.5 * x, -torch.expm1(-safe) / safe)


def segment_sun_factor(dtau: Float[Tensor, "*batch"], tau_start: Float[Tensor, "*batch"],
                       tau_end: Float[Tensor, "*batch"]) -> Float[Tensor, "*batch"]:
    """The per-segment factor that replaces exp(-tau_sun(midpoint)) in the source J of the
    compositing ``T_before (1 - exp(-dtau)) J``: the closed-form integral of the module docstring
    divided by (1 - exp(-dtau)),

        exp(-tau0) dtau (1 - exp(-x)) / x / (1 - exp(-dtau)),  x = dtau + tau1 - tau0,

    evaluated without overflow for x < 0 (tau_sun falling along the ray) and finite at dtau = 0.
    Elementwise, one value per segment (e.g. (S,))."""
    x = dtau + tau_end - tau_start
    # exp(-tau0) (1 - e^-x) / x, written as exp(-tau0 - x) (1 - e^x) / (-x) where x < 0 (no overflow);
    # both branches are smooth and equal at x = 0, so the gradient is continuous there
    up = torch.clamp(x, min=0.0)
    down = torch.clamp(x, max=0.0)
    lit = torch.where(x >= 0, torch.exp(-tau_start) * one_minus_exp_over(up),
                      torch.exp(-(tau_start + down)) * one_minus_exp_over(-down))
    return lit / one_minus_exp_over(dtau)


def exact_single_scattering(samples: RaySamples, origins: Rays, directions: Rays, extinction: Volume,
                            tau_grid: Volume, spec: GridSpec, sun_dir: Vector3, sigma_mid: PerSegment,
                            near_voxels: float = 8.0) -> tuple[PerSegment, PerSegment, dict]:
    """Per-segment optical thickness and sun factor for the first order (module docstring).

    Args:
        samples: the ray samples (``forward.raymarch.RaySamples``), segments of a ray contiguous.
        origins, directions: (R, 3) camera rays.
        extinction: (nx, ny, nz) km^-1; tau_grid: (nx, ny, nz) per-voxel sun optical depth.
        sun_dir: (3,) unit vector towards the sun.
        sigma_mid: (S,) extinction at the segment midpoints (the plain march's value).
        near_voxels: the exact part of the sun optical depth covers this many voxel edges (largest edge).
    Returns:
        dtau (S,): segment optical thickness (exact where refined, sigma_mid x length elsewhere);
        sun_factor (S,): the factor replacing exp(-tau_sun(mid)) in the single-scattering source;
        info: how many segments and points were refined.
    """
    S = samples.ray_index.numel()
    dt, dev = origins.dtype, origins.device
    ext = extinction.clamp_min(0.0)
    h_max = max(spec.spacing)
    thick_grid = neighbourhood_range(ext) * h_max
    ri, length = samples.ray_index, samples.length
    dtau = sigma_mid * length
    if S == 0:
        return dtau, dtau, dict(refined_segments=0, refined_points=0)
    seg_start = samples.points - 0.5 * length[:, None] * directions[ri]
    with torch.no_grad():
        # boundaries: each ray with n segments has n + 1, stored contiguously
        is_last = torch.ones(S, dtype=torch.bool, device=dev)
        is_last[:-1] = ri[1:] != ri[:-1]
        first_of_ray = torch.ones(S, dtype=torch.bool, device=dev)
        first_of_ray[1:] = ri[1:] != ri[:-1]
        rank = torch.cumsum(first_of_ray.long(), 0) - 1  # active rays before this segment's ray
        start_idx = torch.arange(S, device=dev) + rank
        n_b = S + int(first_of_ray.sum())
        # refine the optical thickness of visible, thick segments
        thick_mid = sample_grid(thick_grid, spec, samples.points)
        tb0 = optical_depth_before(samples, dtau.detach())[0]
        # how much a segment can matter relative to the ray's brightest one: camera + sun optical depth
        total = tb0 + sample_grid(tau_grid.detach(), spec, samples.points.detach(), padding="border").clamp_min(0.0)
        best = torch.full((samples.num_rays,), float("inf"), dtype=dt, device=dev)
        best = best.scatter_reduce(0, ri, total, reduce="amin")
        # every segment in front of a relevant one sets its transmittance: refine those too
        in_front = tb0 < best[ri] + RELATIVE_TAU
        refine = (thick_mid > THICK) & in_front  # (includes every relevant segment: tau_sun >= 0)
        seg_idx = torch.nonzero(refine).squeeze(1)
    if seg_idx.numel():
        exact = line_integral(ext, spec, seg_start[seg_idx], directions[ri[seg_idx]], length[seg_idx])
        dtau = dtau.index_copy(0, seg_idx, exact)
    end_idx = start_idx + 1
    b_ray = torch.empty(n_b, dtype=torch.long, device=dev)
    b_ray[start_idx] = ri
    b_ray[end_idx[is_last]] = ri[is_last]
    b_points = seg_start.new_empty(n_b, 3)
    b_points = b_points.index_copy(0, start_idx, seg_start)
    last = torch.nonzero(is_last).squeeze(1)
    b_points = b_points.index_copy(0, end_idx[last], seg_start[last] + length[last, None] * directions[ri[last]])
    # border padding: between the outermost voxel centres and the box faces the optical depth is the
    # outermost centres' (zero padding would ramp it to 0 there)
    tau_b = sample_grid(tau_grid, spec, b_points, padding="border").clamp_min(0.0)
    with torch.no_grad():
        tb = optical_depth_before(samples, dtau.detach())[0]
        cam_b = torch.empty(n_b, dtype=dt, device=dev)
        cam_b[start_idx] = tb
        cam_b[end_idx[last]] = (tb + dtau.detach())[last]
        thick_b = sample_grid(thick_grid, spec, b_points.detach())
        lit = (thick_b > THICK) & (cam_b + tau_b.detach() < best[b_ray] + RELATIVE_TAU)
        pt_idx = torch.nonzero(lit).squeeze(1)
    if pt_idx.numel():
        exact_b = sun_optical_depth(b_points[pt_idx], ext, tau_grid, spec, sun_dir, near_voxels * h_max)
        tau_b = tau_b.index_copy(0, pt_idx, exact_b)
    factor = segment_sun_factor(dtau, tau_b[start_idx], tau_b[end_idx])
    return dtau, factor, dict(refined_segments=int(seg_idx.numel()), refined_points=int(pt_idx.numel()))
