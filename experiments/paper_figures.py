"""Reproduce the set-ups of the paper's Fig. 7 (a cumulus with the sun at 65, 10 and 5 degrees) and
Fig. 8 (a distant cumulonimbus, bluish at noon and reddish at sunset through the air in front of
it), rendered with the full model: reference pattern + diffusion (auto), sky light from 26 sky
elements of the Rayleigh + Mie atmosphere, ground, aerial perspective.

Writes docs/img/paper_fig7.png and docs/img/paper_fig8.png and prints each render's stage times.
Usage: python experiments/paper_figures.py [--size 160]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from PIL import Image

from cloudfit.imageio import linear_to_srgb
from cloudfit.modelling import grow_cloud
from cloudfit.scene import build_scene, parse_scene
from forward.render import render


def scene(balls, sun_el, sun_az, cam_pos, look_at, size, fov, extinction=40.0):
    return {
        "density": {"metaballs": [dict(centre=[float(x) for x in c], radius=float(r), density=float(d))
                                  for c, r, d in zip(balls.centres, balls.radii, balls.densities, strict=True)],
                    "resolution": 96},
        "medium": {"extinction_scale": extinction, "albedo": 0.99, "g": 0.85},
        "sun": {"elevation_deg": sun_el, "azimuth_deg": sun_az},
        "sky": {"model": "atmosphere", "altitude_km": 0.0, "ground_albedo": 0.1},
        "camera": {"position": cam_pos, "look_at": look_at, "fov_deg": fov, "width": size, "height": size},
        "render": {"multiple_scattering": "auto", "sky_elements": 26},
    }


def shoot(d):
    st = build_scene(parse_scene(d))
    t = time.perf_counter()
    with torch.no_grad():
        out = render(st.density, st.medium, st.sun, st.sky, st.camera, st.settings, st.ray_hull())
    dt = time.perf_counter() - t
    print(f"  {dt:.1f} s", {k: round(v, 2) for k, v in out.timings.items()}, out.info.get("chosen"))
    return out.radiance.numpy()


def to_png(images, exposures, path):
    tiles = [(linear_to_srgb(im * 2.0**e) * 255 + 0.5).astype(np.uint8) for im, e in zip(images, exposures, strict=True)]
    Image.fromarray(np.concatenate(tiles, 1)).save(path, optimize=True)
    print("wrote", path)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=160)
    args = ap.parse_args()
    cu = grow_cloud("cumulus", seed=3)
    lo, hi = cu.bounds()
    mid = [(a + b) / 2 for a, b in zip(lo, hi, strict=True)]
    imgs, exps = [], []
    for el in (65.0, 10.0, 5.0):
        print(f"Fig. 7: sun at {el} deg")
        # sun ahead-left of the camera so the low sun is partly behind the cloud (bright edges)
        im = shoot(scene(cu, el, 60.0, [mid[0], mid[1] - 7.0, 0.6], mid, args.size, 35.0))
        imgs.append(im)
        exps.append(float(np.log2(0.8 / np.percentile(im.mean(-1), 99.5))))
    to_png(imgs, exps, "docs/img/paper_fig7.png")

    cb = grow_cloud("cumulonimbus", seed=3)
    lo, hi = cb.bounds()
    mid = [(a + b) / 2 for a, b in zip(lo, hi, strict=True)]
    imgs, exps = [], []
    for el, az in ((60.0, 200.0), (4.0, 180.0)):
        print(f"Fig. 8: cumulonimbus 40 km away, sun at {el} deg")
        im = shoot(scene(cb, el, az, [mid[0], mid[1] - 40.0, 0.3], [mid[0], mid[1], mid[2] * 0.8], args.size, 24.0))
        imgs.append(im)
        exps.append(float(np.log2(0.8 / np.percentile(im.mean(-1), 99.5))))
        cloud = im[args.size // 3 : 2 * args.size // 3, args.size // 3 : 2 * args.size // 3].reshape(-1, 3).mean(0)
        print(f"  mean RGB of the cloud's centre: {cloud.round(4)}, B/R = {cloud[2] / cloud[0]:.2f}")
    to_png(imgs, exps, "docs/img/paper_fig8.png")


if __name__ == "__main__":
    main()
