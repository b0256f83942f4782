"""Orders >= 2 on slabs: discrete ordinates (n = 4, 6) and the diffusion against DISORT.

Slab 1 km thick on 16 cells (cubic voxels, 6 km wide), renderer defaults otherwise (ms_downsample 2,
exact first order), albedo 0.99, HG g = 0.85, sun 0 / 60 deg from zenith; views at 0 / 40 / 70 deg
on both azimuth sides (+ = the sun's side), reflected (R) and transmitted (T). DISORT:
PythonicDISORT with 128 streams and the Nakajima-Tanaka corrections (tests/test_montecarlo.py's
helper). The multiple-scattering source is solved once per slab and reused for every view.

    python experiments/ordinates_slabs.py   # -> docs/data/ordinates_slabs.csv (one torch thread)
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

import forward.orders as orders  # noqa: E402
from forward.camera import PinholeCamera  # noqa: E402
from forward.grid import slab_grid  # noqa: E402
from forward.lights import ConstantSky, Medium, Sun  # noqa: E402
from forward.render import RenderSettings, render  # noqa: E402

from test_montecarlo import disort_radiance  # noqa: E402

OUT = ROOT / "docs" / "data" / "ordinates_slabs.csv"
D = torch.float64


def _solve_once(original, cache: dict):
    """``original`` (the multiple-scattering source, view-independent for these methods) computed on
    the first call only and its time kept in ``cache["t"]``; later calls (the other views) reuse it."""

    def cached(*a, **k):
        if "v" not in cache:
            t0 = time.perf_counter()
            cache["v"] = original(*a, **k)
            cache["t"] = time.perf_counter() - t0
        return cache["v"]

    return cached


def slab_view_camera(view_zenith_deg: float, side: int, reflected: bool) -> PinholeCamera:
    """A 3 x 3 px camera 4 km from the slab's centre seeing the light that leaves it at
    ``view_zenith_deg`` from the zenith (reflected) or the nadir (transmitted), on the sun's side
    (``side`` = +1, the sun in the x-z plane at +x) or the far side (-1)."""
    v = math.radians(view_zenith_deg)
    target = torch.tensor([0.0, 0.0, 0.5], dtype=D)
    d = torch.tensor([side * math.sin(v), 0.0, (1 if reflected else -1) * math.cos(v)], dtype=D)
    up = torch.tensor([0.0, 1.0, 0.0], dtype=D) if view_zenith_deg == 0 else torch.tensor([0.0, 0.0, 1.0], dtype=D)
    return PinholeCamera(target + 4.0 * d, target, up, 2.0, 3, 3)


def main() -> None:
    torch.set_num_threads(1)
    rows = []
    grid = slab_grid(16, half=3.0, dtype=D)
    views = [(vz, side, refl) for vz in (0.0, 40.0, 70.0) for side in (1, -1) for refl in (True, False)
             if not (vz == 0.0 and side == -1)]
    configs = [("diffusion", 0), ("discrete_ordinates", 4), ("discrete_ordinates", 6)]
    for tau in (10.0, 20.0):
        for sun_zenith in (0.0, 60.0):
            s = math.radians(sun_zenith)
            med = Medium(torch.tensor(tau, dtype=D), 0.99, 0.85, "henyey_greenstein", 0.0)
            sun = Sun(torch.tensor([math.sin(s), 0.0, math.cos(s)], dtype=D), torch.ones(3, dtype=D))
            mus = [math.cos(math.radians(v)) * (1 if r else -1) for v, sd, r in views]
            phis = [(0.0 if sd > 0 else math.pi) - math.pi for v, sd, r in views]
            ref, *_ = disort_radiance(tau, 0.99, 0.85, math.cos(s), mus, phis)
            for method, n in configs:
                cache: dict = {}
                original = orders.higher_order_source
                orders.higher_order_source = _solve_once(original, cache)
                try:
                    for (vz, side, refl), r in zip(views, ref, strict=True):
                        cam = slab_view_camera(vz, side, refl)
                        st = RenderSettings(multiple_scattering=method, ordinates_n=max(n, 2))
                        res = render(grid, med, sun, ConstantSky(torch.zeros(3, dtype=D)), cam, st)
                        single = float(res.components["sun_single"][1, 1, 0])
                        total = float(res.radiance[1, 1, 0])
                        view = f"{'R' if refl else 'T'}{vz:.0f}{'+' if side > 0 else '-'}"
                        rows.append(dict(tau=tau, sun_zenith=sun_zenith, view=view,
                                         method=method if n == 0 else f"ordinates n={n}", disort=r,
                                         total_error=round(total / r - 1, 4),
                                         ms_error=round((total - single) / (r - single) - 1, 4),
                                         solve_seconds=round(cache["t"], 2)))
                        print(rows[-1], flush=True)
                finally:
                    orders.higher_order_source = original
    OUT.parent.mkdir(parents=True, exist_ok=True)
    with open(OUT, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    main()
