"""Accuracy and cost of the per-voxel optical depth towards a direction (forward/transmittance.py).

Candidates (all O(voxels), differentiable in extinction and direction):

* ``sweep_bilinear`` -- the previous method: slice sweep along the axis with the largest |d_a| / h_a,
  each slice's optical depth = bilinear lookup of the previous slice's at the shifted point +
  trapezoid segment. On cubic voxels this is also candidate (b) (the axis with the largest
  world-space |d_a| is the same axis), so (b) gets no row of its own.
* ``sweep_cubic_mc`` -- (c): the same sweep with a Catmull-Rom lateral lookup clamped to the two
  bracketing values per axis (monotonicity-preserving limiter).
* ``rotated`` -- (a): resample the extinction on a grid aligned with the direction (spacing
  min(h), at most 4x the voxel count), cumulative trapezoid along the direction, trilinear lookup
  back at the voxel centres (two interpolations in all).
* ``shear_lin_lin`` / ``shear_lin_cubic`` / ``shear_cubic_cubic`` -- (d): the sheared sweep of
  ``forward.transmittance`` (rays on a lattice that shifts by whole voxels from slice to slice;
  the extinction sampled on the rays, the rays' optical depth interpolated back to the centres once)
  with linear or Catmull-Rom lateral interpolation for the sampling / for the way back.
  ``shear_cubic_cubic`` is what ``optical_depth_towards`` does.
* ``exact_tau`` -- not a method: the slab's exact voxel-centre optical depth of the trilinear field
  (fine quadrature), to show the renderer's own error floor; for metaballs, the exact integral of the
  trilinear voxelization (the floor of any method that integrates the voxel field).

Cases (float64):

* slab: GridSpec((-3,-3,-h),(3,3,1+h),(96,96,18)), h = 1/16 km (and h = 1/32 at 60 deg), density 1 in
  z-slices 1..16, extinction 2 km^-1 (tau = 2), sun 60 or 75 deg from zenith in the x-z plane. tau
  error: mean and max relative error at the slab's voxel centres, away from the lateral faces, vs
  fine quadrature of ``forward.grid.sample_grid`` (the trilinear field). radiance: first-order
  reflected radiance from ``forward.render.render`` (camera 3 km away, 20 deg from zenith, inner
  5 x 5 of 9 x 9 pixels) vs the analytic plane-parallel single-scattering solution, mean signed
  relative error.
* metaballs: the two balls of tests/test_transmittance.py, direction (0.3, 0.2, 0.9), mean relative
  error vs the exact polynomial integral (``forward.metaballs.metaball_optical_depth``) over voxels
  with extinction > 1, at 24 / 48 / 96 voxels across.
* time: 96^3 and 128^3 random extinction, float32, direction (0.3, 0.2, 0.9), one thread, median of
  3 (the candidates take turns in each round, so that other processes on shared cores slow them
  alike), forward and forward + backward; and the 26 sky-element directions (axes and diagonals) at
  128^3 for the old and the chosen method.

The CSV holds errors as fractions (radiance: signed, negative = too dark) and times in seconds.

Usage: OMP_NUM_THREADS=1 python experiments/transmittance_accuracy.py [--out docs/data/transmittance_accuracy.csv]
       [--quick] (skips 96-voxel metaballs, the 128^3 timings and the rotated candidate's timings)
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import statistics
import sys
import time
from functools import partial

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import forward.render as render_module  # noqa: E402
from forward.camera import PinholeCamera  # noqa: E402
from forward.grid import DensityGrid, GridSpec, sample_grid  # noqa: E402
from forward.lights import ConstantSky, Medium, Sun  # noqa: E402
from forward.metaballs import grid_spec_for_metaballs, metaball_optical_depth, voxelize_metaballs  # noqa: E402
from forward.phase import phase_function  # noqa: E402
from forward.raymarch import ray_box_interval  # noqa: E402
from forward.sky_light import sky_elements  # noqa: E402
from forward.transmittance import _sheared_sweep  # noqa: E402

D = torch.float64


# ----------------------------------------------------------------------------------------------
# candidates that are not in forward/transmittance.py


def _bilinear_lookup(x: torch.Tensor, shift: list[float], s: torch.Tensor) -> torch.Tensor:
    """Values of a slice (n1, n2) at every centre + ``s`` voxels, bilinear, zero outside."""
    n1, n2 = x.shape
    i = torch.arange(n1, dtype=x.dtype) + s[0]
    j = torch.arange(n2, dtype=x.dtype) + s[1]
    gy = (2.0 * i + 1.0) / n1 - 1.0
    gx = (2.0 * j + 1.0) / n2 - 1.0
    grid = torch.stack(torch.broadcast_tensors(gx[None, :], gy[:, None]), -1)[None]
    return F.grid_sample(x[None, None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0, 0]


def _catmull_rom(f):
    f2, f3 = f * f, f * f * f
    return (0.5 * (-f3 + 2 * f2 - f), 0.5 * (3 * f3 - 5 * f2) + 1, 0.5 * (-3 * f3 + 4 * f2 + f), 0.5 * (f3 - f2))


def _mc_cubic_lookup(x: torch.Tensor, shift: list[float], s: torch.Tensor) -> torch.Tensor:
    """Values at every centre + ``s`` voxels: per axis Catmull-Rom clamped to the two bracketing taps."""
    out = x
    for dim in range(2):
        q = math.floor(shift[dim])
        f = s[dim] - q
        m = out.shape[dim]
        pad = [0, 0, 0, 0]
        pad[(1 - dim) * 2 : (1 - dim) * 2 + 2] = [3, 3]
        p = F.pad(out, pad)
        taps = [p.narrow(dim, 3 + q + c, m) for c in (-1, 0, 1, 2)]
        w = _catmull_rom(f)
        v = w[0] * taps[0] + w[1] * taps[1] + w[2] * taps[2] + w[3] * taps[3]
        out = torch.minimum(torch.maximum(v, torch.minimum(taps[1], taps[2])), torch.maximum(taps[1], taps[2]))
    return out


def sweep(extinction: torch.Tensor, spec: GridSpec, direction, lookup=_bilinear_lookup) -> torch.Tensor:
    """The previous method (slice sweep re-interpolating the optical depth at every slice)."""
    d = torch.as_tensor(direction, dtype=extinction.dtype)
    d = d / d.norm()
    h = spec.spacing
    dv = [float(x) for x in d.detach()]
    axis = max(range(3), key=lambda a: abs(dv[a]) / h[a])
    others = [a for a in range(3) if a != axis]
    perm = [axis] + others
    sigma = extinction.permute(*perm)
    n = sigma.shape[0]
    t = h[axis] / d[axis].abs()
    s = torch.stack([d[others[0]] * t / h[others[0]], d[others[1]] * t / h[others[1]]])
    sv = [float(v) for v in s.detach()]
    order = range(n - 1, -1, -1) if dv[axis] > 0 else range(n)
    slices = [None] * n
    prev_tau = prev_sigma = None
    for k in order:
        if prev_tau is None:
            tau = sigma[k] * (0.5 * t)
        else:
            tau = lookup(prev_tau, sv, s) + 0.5 * t * (sigma[k] + lookup(prev_sigma, sv, s))
        slices[k] = tau
        prev_tau, prev_sigma = tau, sigma[k]
    return torch.stack(slices, 0).permute(*[perm.index(a) for a in range(3)]).contiguous()


def rotated(extinction: torch.Tensor, spec: GridSpec, direction, max_factor: float = 4.0) -> torch.Tensor:
    """(a): resample on a direction-aligned grid, integrate along it, sample back trilinearly."""
    dt = extinction.dtype
    d = torch.as_tensor(direction, dtype=dt)
    e3 = d / d.norm()
    helper = torch.zeros(3, dtype=dt)
    helper[int(torch.argmin(e3.detach().abs()))] = 1.0
    e1 = torch.linalg.cross(e3, helper)
    e1 = e1 / e1.norm()
    e2 = torch.linalg.cross(e3, e1)
    rot = torch.stack([e1, e2, e3], 0)  # world -> rotated coordinates
    lo = torch.tensor(spec.lower, dtype=dt)
    hi = torch.tensor(spec.upper, dtype=dt)
    corners = torch.stack([torch.where(torch.tensor([(c >> q) & 1 for q in range(3)], dtype=torch.bool), hi, lo)
                           for c in range(8)])
    proj = (corners @ rot.detach().T)
    ulo, uhi = proj.min(0).values, proj.max(0).values
    hr = min(spec.spacing)
    nvox = spec.num_voxels
    for _ in range(20):
        shape = [int(math.ceil(float(b - a) / hr)) + 2 for a, b in zip(ulo, uhi, strict=True)]
        if shape[0] * shape[1] * shape[2] <= max_factor * nvox:
            break
        hr *= 1.1
    rlo = [float(a) - hr for a in ulo]
    rspec = GridSpec(tuple(rlo), tuple(a + n_ * hr for a, n_ in zip(rlo, shape, strict=True)), tuple(shape))
    u = rspec.voxel_centres(dtype=dt)  # rotated coordinates of the rotated grid's centres
    world = u @ rot  # (..., 3) world positions
    inside = ((world >= lo) & (world <= hi)).all(-1)
    sig_r = torch.where(inside, sample_grid(extinction, spec, world), torch.zeros((), dtype=dt))
    seg = 0.5 * hr * (sig_r[..., 1:] + sig_r[..., :-1])
    tail = torch.flip(torch.cumsum(torch.flip(seg, [-1]), -1), [-1])
    tau_r = torch.cat([tail, torch.zeros_like(sig_r[..., :1])], -1)
    cen = spec.voxel_centres(dtype=dt) @ rot.T
    return sample_grid(tau_r, rspec, cen)


CANDIDATES = {
    "sweep_bilinear": sweep,
    "sweep_cubic_mc": partial(sweep, lookup=_mc_cubic_lookup),
    "rotated": rotated,
    "shear_lin_lin": partial(_sheared_sweep, sample_cubic=False, back_cubic=False),
    "shear_lin_cubic": partial(_sheared_sweep, sample_cubic=False, back_cubic=True),
    "shear_cubic_cubic": _sheared_sweep,
}


# ----------------------------------------------------------------------------------------------
# cases


def slab_grid(h: float):
    nz = int(round(1 / h))
    nl = int(round(6 / h))
    spec = GridSpec((-3.0, -3.0, -h), (3.0, 3.0, 1.0 + h), (nl, nl, nz + 2))
    values = torch.zeros(spec.shape, dtype=D)
    values[:, :, 1 : nz + 1] = 1.0
    return spec, values


def sun_vector(zenith_deg: float) -> torch.Tensor:
    z = math.radians(zenith_deg)
    return torch.tensor([math.sin(z), 0.0, math.cos(z)], dtype=D)


def slab_exact_column(spec: GridSpec, sigma: torch.Tensor, d: torch.Tensor, n_quad: int = 20000) -> torch.Tensor:
    """Exact optical depth of the trilinear field from (x0, 0, z_j) along d (x-independent inside)."""
    zc = spec.axis_centres(2, dtype=D)
    length = (spec.upper[2] - zc) / d[2]
    u = (torch.arange(n_quad, dtype=D) + 0.5) / n_quad
    x0 = spec.lower[0] + 0.1
    pts = torch.stack([x0 + u * length[:, None] * d[0], torch.zeros_like(u * length[:, None]),
                       zc[:, None] + u * length[:, None] * d[2]], -1)
    return sample_grid(sigma, spec, pts).sum(-1) * length / n_quad


def slab_exact_field(sigma, spec, d):
    return slab_exact_column(spec, sigma, d).expand(spec.shape).clone()


def slab_tau_error(method, h: float, zenith: float) -> tuple[float, float]:
    spec, values = slab_grid(h)
    sigma = 2.0 * values
    d = sun_vector(zenith)
    tau = method(sigma, spec, d)
    exact = slab_exact_column(spec, sigma, d)
    xc = spec.axis_centres(0, dtype=D)
    interior = (xc > spec.lower[0] + 0.5) & (xc < spec.upper[0] - 1.1 * math.tan(math.radians(zenith)) - 0.2)
    nz = spec.shape[2] - 2
    got = tau[interior][:, :, 1 : nz + 1]
    ref = exact[1 : nz + 1]
    rel = (got - ref).abs() / ref
    return float(rel.mean()), float(rel.max())


def analytic_reflection(tau, omega, p, mu0, mu):
    return omega * p * mu0 / (mu0 + mu) * (1 - torch.exp(-tau * (1 / mu0 + 1 / mu)))


def slab_radiance_error(method, h: float, zenith: float, view_zenith: float = 20.0) -> float:
    spec, values = slab_grid(h)
    grid = DensityGrid(values, spec)
    medium = Medium(2.0, 0.9, 0.7, "henyey_greenstein", 0.0)
    sun_dir = sun_vector(zenith)
    vz = math.radians(view_zenith)
    target = torch.tensor([-2.0, 0.0, 0.5], dtype=D)  # every sun ray from the viewed voxels exits at the top
    pos = target + 3.0 * torch.tensor([0.0, -math.sin(vz), math.cos(vz)], dtype=D)
    cam = PinholeCamera(pos, target, torch.tensor([0.0, 0.0, 1.0], dtype=D), 12.0, 9, 9)
    saved = render_module.optical_depth_towards
    render_module.optical_depth_towards = method
    try:
        res = render_module.render(grid, medium, Sun(sun_dir, torch.ones(3, dtype=D)), ConstantSky(torch.zeros(3, dtype=D)),
                                   cam, render_module.RenderSettings(step_voxels=0.25))
    finally:
        render_module.optical_depth_towards = saved
    _, rd = cam.generate_rays()
    mu = rd[..., 2].abs()
    p = phase_function((rd * sun_dir).sum(-1), 0.7, "henyey_greenstein", 0.0)
    expected = analytic_reflection(2.0, 0.9, p, torch.tensor(math.cos(math.radians(zenith)), dtype=D), mu)
    return float(((res.radiance[..., 0] - expected) / expected)[2:7, 2:7].mean())


BALLS = (torch.tensor([[0.0, 0.0, 0.0], [0.4, 0.3, 0.2]], dtype=D), torch.tensor([1.0, 0.7], dtype=D),
         torch.tensor([1.0, 1.5], dtype=D))
META_DIR = torch.tensor([0.3, 0.2, 0.9], dtype=D) / torch.tensor([0.3, 0.2, 0.9], dtype=D).norm()


def metaball_case(res: int):
    c, r, dens = BALLS
    spec = grid_spec_for_metaballs(c, r, res)
    sigma = 10 * voxelize_metaballs(c, r, dens, spec)
    cen = spec.voxel_centres(dtype=D).reshape(-1, 3)
    exact = 10 * metaball_optical_depth(cen, META_DIR.expand_as(cen), c, r, dens).reshape(spec.shape)
    return spec, sigma, exact


def metaball_error(method, res: int) -> float:
    spec, sigma, exact = metaball_case(res)
    tau = method(sigma, spec, META_DIR)
    inside = sigma > 1
    return float(((tau - exact).abs()[inside] / exact[inside].clamp_min(0.5)).mean())


def metaball_trilinear_floor(res: int, n_quad: int = 1000) -> float:
    """Error of the exact integral of the trilinear voxel field (fine quadrature) vs the metaballs."""
    spec, sigma, exact = metaball_case(res)
    inside = sigma > 1
    o = spec.voxel_centres(dtype=D)[inside]
    _, t_far = ray_box_interval(o, META_DIR.expand_as(o), spec)
    u = (torch.arange(n_quad, dtype=D) + 0.5) / n_quad
    parts = []
    for a in range(0, o.shape[0], 2000):
        pts = o[a : a + 2000, None] + (u[None, :, None] * t_far[a : a + 2000, None, None]) * META_DIR
        parts.append(sample_grid(sigma, spec, pts).sum(-1) * t_far[a : a + 2000] / n_quad)
    tau = torch.cat(parts)
    return float(((tau - exact[inside]).abs() / exact[inside].clamp_min(0.5)).mean())


def _timing_case(n: int):
    spec = GridSpec((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (n, n, n))
    x = torch.rand(n, n, n, generator=torch.Generator().manual_seed(0))
    return spec, x


def interleaved_timings(methods: dict, n: int, rounds: int) -> dict[str, tuple[float, float]]:
    """Median forward and forward + backward time per method; the methods take turns in every round
    so that load from other processes on shared cores hits all of them alike."""
    spec, x = _timing_case(n)
    d = META_DIR.float()
    xg = x.clone().requires_grad_()
    jobs = {}
    for name, method in methods.items():
        jobs[name] = (lambda m=method: m(x, spec, d), lambda m=method: m(xg, spec, d).sum().backward())
        for job in jobs[name]:
            job()  # warm-up
    times = {name: ([], []) for name in methods}
    for _ in range(rounds):
        for name, (fwd, bwd) in jobs.items():
            for job, out in zip((fwd, bwd), times[name], strict=True):
                t0 = time.perf_counter()
                job()
                out.append(time.perf_counter() - t0)
    return {name: (statistics.median(a), statistics.median(b)) for name, (a, b) in times.items()}


def interleaved_sky_times(methods: dict, n: int = 128, rounds: int = 3) -> dict[str, float]:
    """Median time of the 26 sky-element directions (axes and diagonals, float32) per method."""
    spec, x = _timing_case(n)
    dirs = sky_elements(26).directions.float()
    times = {name: [] for name in methods}
    for _ in range(rounds):
        for name, method in methods.items():
            t0 = time.perf_counter()
            for k in range(dirs.shape[0]):
                method(x, spec, dirs[k])
            times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(v) for name, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs", "data",
                                                  "transmittance_accuracy.csv"))
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--rounds", type=int, default=3, help="timing rounds (median)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    nan = float("nan")
    rows = []
    for name, method in list(CANDIDATES.items()) + [("exact_tau", None)]:
        row = {"method": name}
        if method is None:
            for zen in (60, 75):
                row[f"slab{zen}_tau_mean"] = row[f"slab{zen}_tau_max"] = 0.0
                row[f"slab{zen}_radiance"] = slab_radiance_error(slab_exact_field, 1 / 16, zen)
            row["slab60_h32_tau_mean"] = 0.0
            row["slab60_h32_radiance"] = slab_radiance_error(slab_exact_field, 1 / 32, 60)
            for res in (24, 48, 96):
                row[f"meta{res}"] = metaball_trilinear_floor(res) if res < 96 else nan
            for key in ("t96_fwd", "t96_fwd_bwd"):
                row[key] = nan
            rows.append(row)
            continue
        for zen in (60, 75):
            row[f"slab{zen}_tau_mean"], row[f"slab{zen}_tau_max"] = slab_tau_error(method, 1 / 16, zen)
            row[f"slab{zen}_radiance"] = slab_radiance_error(method, 1 / 16, zen)
        row["slab60_h32_tau_mean"] = slab_tau_error(method, 1 / 32, 60)[0]
        row["slab60_h32_radiance"] = slab_radiance_error(method, 1 / 32, 60)
        for res in (24, 48, 96):
            row[f"meta{res}"] = metaball_error(method, res) if not (args.quick and res == 96) else nan
        row["t96_fwd"] = row["t96_fwd_bwd"] = nan  # filled below
        rows.append(row)
        print(f"accuracy done: {name}", flush=True)

    methods = {row["method"]: CANDIDATES[row["method"]] for row in rows if row["method"] in CANDIDATES}
    for n in (96,) if args.quick else (96, 128):
        measured = interleaved_timings(methods, n, args.rounds)
        for row in rows:
            if row["method"] in measured:
                row[f"t{n}_fwd"], row[f"t{n}_fwd_bwd"] = measured[row["method"]]
        print(f"timings done: {n}^3", flush=True)
    sky = {} if args.quick else interleaved_sky_times({k: methods[k] for k in ("sweep_bilinear", "shear_cubic_cubic")})
    for row in rows:
        row.setdefault("t128_fwd", nan)
        row.setdefault("t128_fwd_bwd", nan)
        row["t128_sky26"] = sky.get(row["method"], nan)

    keys = list(rows[0].keys())
    pct = [k for k in keys if k.startswith(("slab", "meta"))]
    width = {k: max(len(k), 7) + 1 for k in keys[1:]}
    print(f"\nerrors in % (radiance: signed), times in s (float32, 1 thread, median of {args.rounds}); "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'method':18s}" + "".join(f"{k:>{width[k]}s}" for k in keys[1:]))
    for row in rows:
        print(f"{row['method']:18s}" + "".join(
            f"{100 * row[k]:{width[k]}.3f}" if k in pct else f"{row[k]:{width[k]}.3f}" for k in keys[1:]))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for row in rows:
            w.writerow({k: (v if isinstance(v, str) else f"{v:.6g}") for k, v in row.items()})
    print(f"wrote {os.path.abspath(args.out)}")


if __name__ == "__main__":
    main()
