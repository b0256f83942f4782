"""First-order (single) scattering of a uniform slab in optically thick voxels: the renderer vs the
analytic plane-parallel solution, for render.first_order = "midpoint" (the plain ray march) and
"exact" (forward/first_order.py).

Slab 1 km thick on ``nz`` cells (one empty cell above and below), optical thickness tau, so a voxel
holds sigma h = tau / nz. Two voxel shapes: cubic (the renderer's usual case; the sun sweep runs
along x for a sun 60-75 deg from zenith) and flat (lateral cells 0.5 km, the sweep runs along z).
Both 12 km wide (a sun 75 deg from zenith crosses 3.7 km sideways through the slab; narrower slabs
let it in through their sides). Camera above (reflection) or below (transmission) at 20 / 50 deg
from the vertical, sun 0 / 60 / 75 deg from zenith, HG g = 0.7, albedo 0.9, float64. Error: largest
|relative error| over the 5x5 central pixels.

    python experiments/first_order_thick_voxels.py   # -> docs/data/first_order_thick_voxels.csv
"""

from __future__ import annotations

import csv
import math
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from forward.camera import PinholeCamera  # noqa: E402
from forward.grid import DensityGrid, GridSpec  # noqa: E402
from forward.lights import ConstantSky, Medium, Sun  # noqa: E402
from forward.phase import phase_function  # noqa: E402
from forward.render import RenderSettings, render  # noqa: E402

from test_render_slab import analytic  # noqa: E402  (the analytic plane-parallel single scattering)

OUT = Path(__file__).resolve().parents[1] / "docs" / "data" / "first_order_thick_voxels.csv"


def slab(nz: int, voxels: str, half: float) -> DensityGrid:
    h = 1.0 / nz
    nxy = int(round(2 * half / h)) if voxels == "cubic" else int(round(2 * half / 0.5))
    spec = GridSpec((-half, -half, -h), (half, half, 1.0 + h), (nxy, nxy, nz + 2))
    v = torch.zeros(spec.shape, dtype=torch.float64)
    v[:, :, 1 : 1 + nz] = 1.0
    return DensityGrid(v, spec)


def case(grid, tau, sun_zenith, view_zenith, reflect, method, step_voxels=0.5):
    medium = Medium(tau, 0.9, 0.7, "henyey_greenstein", 0.0)
    sz = math.radians(sun_zenith)
    sun_dir = torch.tensor([math.sin(sz), 0.0, math.cos(sz)], dtype=torch.float64)
    vz = math.radians(view_zenith)
    target = torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)
    side = 1.0 if reflect else -1.0
    pos = target + 3.0 * torch.tensor([0.0, -math.sin(vz), side * math.cos(vz)], dtype=torch.float64)
    cam = PinholeCamera(pos, target, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 4.0, 9, 9)
    res = render(grid, medium, Sun(sun_dir, torch.ones(3, dtype=torch.float64)), ConstantSky(torch.zeros(3, dtype=torch.float64)),
                 cam, RenderSettings(step_voxels=step_voxels, first_order=method))
    _, d = cam.generate_rays()
    mu = -side * d[..., 2]
    p = phase_function((d * sun_dir).sum(-1), 0.7, "henyey_greenstein", 0.0)
    expected = analytic(torch.tensor(tau, dtype=torch.float64), 0.9, p, torch.tensor(math.cos(sz), dtype=torch.float64), mu,
                        reflect)
    inner = (slice(2, 7), slice(2, 7))
    rel = ((res.radiance[..., 0] - expected) / expected)[inner]
    worst = rel.flatten()[rel.abs().flatten().argmax()]
    return float(worst), res.info.get("first_order", {})


def main() -> None:
    torch.set_num_threads(1)
    rows = []
    nz = 16
    for voxels, half in (("cubic", 6.0), ("flat", 12.0)):
        for sigma_h in (0.03125, 0.125, 0.25, 0.5, 1.25, 2.0, 4.0):
            tau = sigma_h * nz
            grid = slab(nz, voxels, half)
            for sun_zenith in (0.0, 60.0, 75.0):
                for view_zenith in (20.0, 50.0):
                    for reflect in (True, False):
                        for method in ("midpoint", "exact"):
                            t0 = time.perf_counter()
                            err, fo = case(grid, tau, sun_zenith, view_zenith, reflect, method)
                            rows.append(dict(voxels=voxels, sigma_h=sigma_h, tau=tau, sun_zenith=sun_zenith,
                                             view_zenith=view_zenith, side="R" if reflect else "T", method=method,
                                             rel_error=round(err, 6), seconds=round(time.perf_counter() - t0, 3),
                                             refined_points=fo.get("refined_points", 0)))
                            print(rows[-1], flush=True)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    with open(OUT, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    for method in ("midpoint", "exact"):
        for side in ("R", "T"):
            sel = [r for r in rows if r["method"] == method and r["side"] == side]
            worst = max(sel, key=lambda r: abs(r["rel_error"]))
            print(f"{method} {side}: worst {worst['rel_error']:+.4f} at {worst}")


if __name__ == "__main__":
    main()
