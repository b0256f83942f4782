"""Where the discrete ordinates' slab deficit comes from: the orders >= 2 of a tau-10 slab against
DISORT as the vertical cells, the multiple-scattering grid's coarsening and the angular resolution
are refined one at a time.

Slab 1 km thick (``forward.grid.slab_grid``), 6 km wide on 24 x 24 columns (lateral cells 0.25 km:
the slab is horizontally uniform, so only the vertical resolution is refined; a slab twice as wide
changed T0 by 0.6 points), albedo 0.99, sun overhead; isotropic scattering (no delta-M) and HG
g = 0.85; views R0, T0 and R70 on the sun's side. DISORT: PythonicDISORT, 128 streams
(tests/test_montecarlo.py's helper). Errors are of the orders >= 2 (total minus the true first
order, rendered with multiple_scattering = "none": the ordinates' own first order is the TMS one,
which holds part of the true orders >= 2) and of the total.

    python experiments/ordinates_slab_convergence.py   # -> docs/data/ordinates_slab_convergence.csv (2 threads)
"""

from __future__ import annotations

import csv
import math
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "experiments"))

from ordinates_slabs import slab_view_camera  # noqa: E402

from forward.grid import slab_grid  # noqa: E402
from forward.lights import ConstantSky, Medium, Sun  # noqa: E402
from forward.render import RenderSettings, render  # noqa: E402

from test_montecarlo import disort_radiance  # noqa: E402

OUT = ROOT / "docs" / "data" / "ordinates_slab_convergence.csv"
D = torch.float64
VIEWS = ((0.0, True), (0.0, False), (70.0, True))  # zenith of the view, reflected?
# (vertical cells, ms_downsample, n): the renderer's default first, then one thing refined at a time
CONFIGS = [(16, 2, 4), (16, 1, 4), (32, 1, 4), (64, 1, 4), (16, 2, 8), (32, 1, 8), (64, 1, 8)]


def main() -> None:
    torch.set_num_threads(2)
    rows = []
    tau = 10.0
    for phase, g in (("isotropic", 0.0), ("henyey_greenstein", 0.85)):
        med = Medium(torch.tensor(tau, dtype=D), 0.99, g, phase, 0.0)
        sun = Sun(torch.tensor([0.0, 0.0, 1.0], dtype=D), torch.ones(3, dtype=D))
        mus = [math.cos(math.radians(v)) * (1 if r else -1) for v, r in VIEWS]
        ref, *_ = disort_radiance(tau, 0.99, g, 1.0, mus, [-math.pi] * len(VIEWS))
        for nz, ds, n in CONFIGS:
            grid = slab_grid(nz, half=3.0, nxy=24, dtype=D)
            t0 = time.perf_counter()
            row = dict(phase=phase, g=g, tau=tau, vertical_cells=nz, ms_downsample=ds, ms_cell_optical_depth=tau / nz * ds,
                       ordinates_n=n)
            for (vz, refl), r in zip(VIEWS, ref, strict=True):
                cam = slab_view_camera(vz, 1, refl)
                st = RenderSettings(multiple_scattering="discrete_ordinates", ordinates_n=n, ms_downsample=ds)
                res = render(grid, med, sun, ConstantSky(torch.zeros(3, dtype=D)), cam, st)
                first = render(grid, med, sun, ConstantSky(torch.zeros(3, dtype=D)), cam,
                               RenderSettings(ms_downsample=ds))
                single = float(first.components["sun_single"][1, 1, 0])
                total = float(res.radiance[1, 1, 0])
                view = f"{'R' if refl else 'T'}{vz:.0f}"
                row[f"{view}_ms_error"] = round((total - single) / (r - single) - 1, 4)
                row[f"{view}_total_error"] = round(total / r - 1, 4)
            row["seconds"] = round(time.perf_counter() - t0, 1)
            rows.append(row)
            print(row, flush=True)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    with open(OUT, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    main()
