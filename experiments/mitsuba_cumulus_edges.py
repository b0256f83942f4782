"""Is the cloud's edge right? The cumulus preset under sun + its constant sky (26 elements), cloudfit
against the Mitsuba 3 reference cached by ``experiments/mitsuba_cumulus.py ... sky``
(out/mitsuba_cumulus_8x128_sky.npz: 8 passes x 128 spp), per bin of the pixels' alpha (1 - the
cloud's transmittance along the view): the thin edge (alpha 0.02-0.2), the half-transparent skin
(0.2-0.5), the body (0.5-0.9) and the opaque interior (> 0.9). Per bin: the mean bias, the relative
RMSE per pixel and Mitsuba's own per-pixel noise (of the 8-pass mean, from the passes' spread).

    python experiments/mitsuba_cumulus_edges.py     -> docs/data/mitsuba_cumulus_edges.csv

One torch thread. Needs the cache (the Mitsuba passes); without it, run mitsuba_cumulus.py first.
"""

from __future__ import annotations

import csv
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cloudfit.presets import preset  # noqa: E402
from cloudfit.scene import build_scene, parse_scene  # noqa: E402
from forward.render import render  # noqa: E402

CACHE = ROOT / "out" / "mitsuba_cumulus_8x128_sky.npz"
OUT = ROOT / "docs" / "data" / "mitsuba_cumulus_edges.csv"
BINS = ((0.02, 0.2), (0.2, 0.5), (0.5, 0.9), (0.9, 1.01))


def main() -> None:
    torch.set_num_threads(1)
    if not CACHE.is_file():
        sys.exit(f"{CACHE} is missing: run python experiments/mitsuba_cumulus.py 8 128 sky first")
    sc = build_scene(parse_scene(preset("cumulus")))
    runs = np.load(CACHE)["runs"]
    ref = runs.mean(0)
    rows = []
    for method, n in (("discrete_ordinates", 2), ("discrete_ordinates", 4), ("diffusion", 0)):
        st = dataclasses.replace(sc.settings, multiple_scattering=method, ordinates_n=max(n, 2), sky_elements=26)
        res = render(sc.density, sc.medium, sc.sun, sc.sky, sc.camera, st)
        img, alpha = res.radiance.detach().double().numpy(), res.alpha.detach().numpy()
        for lo, hi in BINS:
            m = (alpha > lo) & (alpha <= hi)
            noise = float(np.sqrt((runs[:, m].var(0, ddof=1) / len(runs)).mean()) / ref[m].mean())
            rmse = float(np.sqrt(((img[m] - ref[m]) ** 2).mean()) / ref[m].mean())
            rows.append(dict(method=method if n == 0 else f"discrete_ordinates n={n}", alpha_from=lo,
                             alpha_to=min(hi, 1.0), pixels=int(m.sum()),
                             mean_bias=round(float(img[m].mean() / ref[m].mean() - 1), 4), pixel_rel_rmse=round(rmse, 4),
                             mitsuba_pixel_noise=round(noise, 4),
                             pixel_model_error=round(float(np.sqrt(max(rmse ** 2 - noise ** 2, 0.0))), 4)))
            print(rows[-1], flush=True)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    with open(OUT, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    main()
