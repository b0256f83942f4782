"""The presets rendered method by method at 512 x 512 px (docs/multiple-scattering.md, "Gallery").

For each preset (cumulus, fractal_cumulus) with its sun and constant sky: single scattering, the
diffusion (26 first-order sky elements + the sky's diffusion), and the discrete ordinates at n = 4
and n = 6 (sun and sky through the solve), side by side at one exposure (the n = 6 image's), with
the time of each render (2 torch threads) in docs/data/method_gallery.csv.

    CLOUDFIT_MAX_MEMORY_GB=16 python experiments/method_gallery.py   # -> docs/img/gallery_<preset>.png,
                                                                     #    docs/data/method_gallery.csv

(At 512^2 the ray march of the diffusion needs about 9 GiB, above the default budget of 8.)
"""

from __future__ import annotations

import csv
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cloudfit.imageio import auto_exposure, linear_to_srgb  # noqa: E402
from cloudfit.presets import PRESET_NAMES, preset  # noqa: E402
from cloudfit.scene import build_scene, parse_scene  # noqa: E402
from forward.render import render  # noqa: E402

SIZE = 512
METHODS = [("none", "none", 2), ("diffusion", "diffusion", 2), ("ordinates n=4", "discrete_ordinates", 4),
           ("ordinates n=6", "discrete_ordinates", 6)]


def main() -> None:
    torch.set_num_threads(2)
    rows = []
    for name in PRESET_NAMES:
        sd = preset(name)
        sd["camera"].update(width=SIZE, height=SIZE)
        sc = build_scene(parse_scene(sd))
        images = {}
        for label, method, n in METHODS:
            st = dataclasses.replace(sc.settings, multiple_scattering=method, ordinates_n=n, sky_elements=26)
            t0 = time.perf_counter()
            with torch.no_grad():
                res = render(sc.density, sc.medium, sc.sun, sc.sky, sc.camera, st)
            dt = time.perf_counter() - t0
            images[label] = res.radiance.double().numpy()
            cloud = res.alpha.numpy() > 0.5
            rows.append(dict(preset=name, method=label, pixels=f"{SIZE}x{SIZE}", seconds=round(dt, 1),
                             mean_cloud_radiance=round(float(images[label][cloud].mean()), 5)))
            print(rows[-1], flush=True)
        exposure = auto_exposure(images["ordinates n=6"])
        tiles = []
        for label, _, _ in METHODS:
            tile = Image.fromarray((linear_to_srgb(images[label] * 2.0**exposure) * 255 + 0.5).astype(np.uint8))
            ImageDraw.Draw(tile).text((8, 8), label, fill=(255, 255, 255))
            tiles.append(tile)
        strip = Image.new("RGB", (SIZE * len(tiles), SIZE))
        for i, tile in enumerate(tiles):
            strip.paste(tile, (i * SIZE, 0))
        out = ROOT / "docs" / "img" / f"gallery_{name}.png"
        strip.save(out)
        print("wrote", out, flush=True)
    with open(ROOT / "docs" / "data" / "method_gallery.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    main()
