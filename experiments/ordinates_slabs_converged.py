"""Do the discrete ordinates converge to DISORT on slabs of every optical thickness when their knobs
are turned up? The slab errors at the renderer's default grid (docs/data/ordinates_slabs.csv) are
mostly the coarse cells at the slab's sharp surface; here the vertical cells are refined until one
cell's optical depth is at most ``CELL_TAU`` (the multiple-scattering grid = the render grid,
``ms_downsample = 1``) and the angular resolution is raised, and the total radiance is compared
with DISORT view by view.

Slab 1 km thick, ``2 x half`` km wide with half = max(12, 2 l_t), l_t = 1 / (sigma (1 - g)) the
transport mean free path, on columns of at most 2 km (the slab is horizontally uniform: the columns
carry the uniform field, and the density ramps down over one column at the edges). Measured first
(n = 8, one thread): a slab 6 km wide, as in the failure maps and docs/data/ordinates_slabs.csv, is
not wide enough: at tau 20, g 0.5, sun 60 deg the transmission is -8.4 / -12.6 % (T0 / T70-) with
half 3 km, -3.1 / -3.5 % with 6, -1.5 / -1.8 % with 12; at tau 1, g 0.85 (l_t = 6.7 km) half 3 -> 6 ->
12 -> 24 km moved R0 by +4.5, +0.3, +0.1 points; with half 24, columns of 4 km gave T0 -2.9 % where
2 km gave -1.7 %. HG phase, views at 0 / 40 / 70 deg on
both azimuth sides (+ = the sun's side), reflected (R) and transmitted (T). DISORT: PythonicDISORT,
128 streams, with its Nakajima-Tanaka corrections (tests/test_montecarlo.py's helper). The
multiple-scattering source is solved once per slab and setting and reused for every view.

    python experiments/ordinates_slabs_converged.py   # -> docs/data/ordinates_slabs_converged.csv
    python experiments/ordinates_slabs_converged.py 7 8   # only these slabs (rows merged into the CSV)

The solves use the default GMRES tolerance (1e-3), as the CSV's rows were measured: at tau 100 that
leaves the transmission far too dark (docs/multiple-scattering.md, "thick columns"); set
``ORDINATES_TOL=1e-5`` to rerun with the tolerance such columns need.
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "experiments"))

from ordinates_slabs import _solve_once, slab_view_camera  # noqa: E402

import forward.orders as orders  # noqa: E402
from cloudfit.fsutil import atomic_path  # noqa: E402
from forward.grid import slab_grid  # noqa: E402
from forward.lights import ConstantSky, Medium, Sun  # noqa: E402
from forward.render import RenderSettings, render  # noqa: E402

from test_montecarlo import disort_radiance  # noqa: E402

OUT = ROOT / "docs" / "data" / "ordinates_slabs_converged.csv"
D = torch.float64
VIEWS = [(vz, side, refl) for vz in (0.0, 40.0, 70.0) for side in (1, -1) for refl in (True, False)
         if not (vz == 0.0 and side == -1)]
# (tau, sun zenith, g, albedo): the failure maps' corners that the default grid fails worst
SLABS = [(1.0, 0.0, 0.85, 0.99), (1.0, 60.0, 0.85, 0.99), (5.0, 60.0, 0.85, 0.99), (20.0, 0.0, 0.85, 0.99),
         (20.0, 60.0, 0.85, 0.99), (20.0, 60.0, 0.5, 0.99), (20.0, 60.0, 0.95, 0.9999), (50.0, 60.0, 0.85, 0.999),
         (100.0, 30.0, 0.85, 0.99)]
# (largest cell optical depth, n); n = 16 not above tau 50 (estimated 10 GB there: 96 k cells x 512 directions)
SETTINGS = [(0.3, 8), (0.15, 12), (0.15, 16)]


def main() -> None:
    torch.set_num_threads(int(os.environ.get("THREADS", "1")))
    only = [int(a) for a in sys.argv[1:]]
    rows = []
    for i, (tau, sun_zenith, g, albedo) in enumerate(SLABS):
        if only and i not in only:
            continue
        s = math.radians(sun_zenith)
        med = Medium(torch.tensor(tau, dtype=D), albedo, g, "henyey_greenstein", 0.0)
        sun = Sun(torch.tensor([math.sin(s), 0.0, math.cos(s)], dtype=D), torch.ones(3, dtype=D))
        mus = [math.cos(math.radians(v)) * (1 if r else -1) for v, sd, r in VIEWS]
        phis = [(0.0 if sd > 0 else math.pi) - math.pi for v, sd, r in VIEWS]
        ref, *_ = disort_radiance(tau, albedo, g, math.cos(s), mus, phis)
        for cell_tau, n in SETTINGS:
            if n > 12 and tau > 50:
                continue
            nz = max(16, math.ceil(tau / cell_tau))
            half = max(12.0, 2.0 / (tau * (1.0 - g)))
            grid = slab_grid(nz, half=half, nxy=math.ceil(half), dtype=D)
            cache: dict = {}
            original = orders.higher_order_source
            orders.higher_order_source = _solve_once(original, cache)
            t0 = time.perf_counter()
            try:
                errors = {}
                for (vz, side, refl), r in zip(VIEWS, ref, strict=True):
                    cam = slab_view_camera(vz, side, refl)
                    st = RenderSettings(multiple_scattering="discrete_ordinates", ordinates_n=n, ms_downsample=1,
                                        ordinates_tol=float(os.environ.get("ORDINATES_TOL", "1e-3")))
                    res = render(grid, med, sun, ConstantSky(torch.zeros(3, dtype=D)), cam, st)
                    view = f"{'R' if refl else 'T'}{vz:.0f}{'+' if side > 0 else '-'}"
                    errors[view] = round(float(res.radiance[1, 1, 0]) / float(r) - 1, 4)
            except Exception as exc:  # the memory check refuses the largest grids: say so in the table
                print(dict(tau=tau, sun_zenith=sun_zenith, vertical_cells=nz, ordinates_n=n,
                           refused=f"{type(exc).__name__}: {str(exc)[:160]}"), flush=True)
                continue
            finally:
                orders.higher_order_source = original
            worst = max(errors.values(), key=abs)
            row = dict(tau=tau, sun_zenith=sun_zenith, g=g, albedo=albedo, half_width_km=round(half, 2), vertical_cells=nz,
                       cell_optical_depth=round(tau / nz, 4), ordinates_n=n, worst_error=worst,
                       within_5pct=int(sum(abs(e) <= 0.05 for e in errors.values())), views=len(errors), **errors,
                       solve_seconds=round(cache.get("t", float("nan")), 1),
                       total_seconds=round(time.perf_counter() - t0, 1))
            rows.append(row)
            print(row, flush=True)
            write_rows(rows)


def write_rows(new_rows: list[dict]) -> None:
    """Merge rows into the CSV (a row replaces the one of the same slab and setting), atomically:
    a run of some slabs (``python ... 7 8``) or one that was killed keeps what the others measured."""
    key_of = lambda r: tuple(str(float(r[k])) for k in ("tau", "sun_zenith", "g", "albedo", "cell_optical_depth",  # noqa: E731
                                                         "ordinates_n"))
    rows = {}
    if OUT.is_file():
        with open(OUT, newline="") as f:
            rows = {key_of(r): r for r in csv.DictReader(f)}
    rows.update({key_of(r): r for r in new_rows})
    ordered = sorted(rows.values(), key=lambda r: (float(r["tau"]), float(r["sun_zenith"]), float(r["g"]),
                                                   -float(r["cell_optical_depth"]), int(r["ordinates_n"])))
    with atomic_path(OUT) as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(ordered[0]))
        w.writeheader()
        w.writerows(ordered)


if __name__ == "__main__":
    main()
