"""How far the quadratic sweep's source dips below zero at a sharp cloud edge.

The Lagrange-quadratic upwind stencil (``render.ordinates_interpolation = "quadratic"``) has
negative weights, so behind a discontinuity the carried radiance, and with it the orders >= 2
source function, can undershoot. The render clamps the source at 0 (``forward/render.py``), so an
undershoot shows as a small positive bias, not as negative pixels. This measures it on the worst
case for a stencil: a uniform cube with sharp faces (no metaball ramp) in a 32^3 grid, sun 30 deg
high and oblique, per voxel optical depths 0.9 / 3 / 9.4, n = 2 and 4, both stencils. Per case:
the sun channel's source towards the camera (sampled along the camera rays) min / max, and the
negative mass the clamp removes / the positive mass.

    OMP_NUM_THREADS=1 python experiments/ordinates_undershoot.py   -> docs/data/ordinates_undershoot.csv
"""

from __future__ import annotations

import csv
import math
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

import forward.ordinates as fo  # noqa: E402
from forward.camera import PinholeCamera  # noqa: E402
from forward.grid import DensityGrid, GridSpec  # noqa: E402
from forward.lights import ConstantSky, Medium, Sun  # noqa: E402
from forward.render import RenderSettings, render  # noqa: E402

D = torch.float64
N = 32


def main() -> int:
    torch.set_num_threads(1)
    seen: list[torch.Tensor] = []
    project, along_rays = fo.project_towards_eye, fo.evaluate_along_rays

    def record_projected(*a, **k):  # smooth enough to sum towards the eye first: (C, nx, ny, nz)
        out = project(*a, **k)
        seen.append(out.detach()[0].flatten())
        return out

    def record_rays(*a, **k):  # per ray-march sample: (S, C)
        out = along_rays(*a, **k)
        seen.append(out.detach()[:, 0])
        return out

    fo.project_towards_eye, fo.evaluate_along_rays = record_projected, record_rays
    spec = GridSpec((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5), (N, N, N))
    dens = torch.zeros(N, N, N, dtype=D)
    dens[8:24, 8:24, 8:24] = 1.0
    grid = DensityGrid(dens, spec)
    cam = PinholeCamera(torch.tensor([1.2, -2.5, 0.6], dtype=D), torch.zeros(3, dtype=D),
                        torch.tensor([0.0, 0.0, 1.0], dtype=D), 30.0, 64, 64)
    el = math.radians(30.0)
    s = torch.tensor([-math.cos(el), 0.3, math.sin(el)], dtype=D)
    sun = Sun(s / s.norm(), torch.ones(3, dtype=D))
    sky = ConstantSky(torch.tensor([0.05, 0.08, 0.15], dtype=D))
    rows = []
    for ext in (30.0, 96.0, 300.0):
        med = Medium(torch.tensor(ext, dtype=D), 0.99, 0.85, "henyey_greenstein", 0.0)
        for n in (2, 4):
            for interp in ("quadratic", "linear"):
                seen.clear()
                settings = RenderSettings(step_voxels=0.5, multiple_scattering="discrete_ordinates", ordinates_n=n,
                                          ms_downsample=1, sky_elements=6, ordinates_interpolation=interp)
                out = render(grid, med, sun, sky, cam, settings)
                j = seen[-1]
                row = dict(voxel_optical_depth=ext * (1.0 / N), n=n, interpolation=interp,
                           source_min_over_max=float(j.min() / j.max()),
                           clamped_over_positive=float(-j.clamp_max(0).sum() / j.clamp_min(0).sum()),
                           image_max=float(out.radiance.max()))
                rows.append(row)
                print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
    path = ROOT / "docs" / "data" / "ordinates_undershoot.csv"
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.5g}" if isinstance(v, float) else v) for k, v in r.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
