"""The cumulus preset (sun only: the sky set to black) rendered by cloudfit's methods and by Mitsuba
3 volpath through the exporter (cloudfit/mitsuba_export.py; Russian roulette off), on the same
machine. Mitsuba's own noise is measured from independent passes and reported; the comparison is on
4x4-pixel blocks of the cloud (alpha > 0.5). The Mitsuba passes are kept in out/ and reused by a
rerun with the same passes and spp.

    python experiments/mitsuba_cumulus.py [passes] [spp]       # sun only -> docs/data/mitsuba_cumulus.csv
    python experiments/mitsuba_cumulus.py [passes] [spp] sky   # sun + the preset's constant sky, 26
                                                               # sky elements -> mitsuba_cumulus_sky.csv
    python experiments/mitsuba_cumulus.py [passes] [spp] atmosphere   # the atmosphere's sun and sky
        # (sky.model = "atmosphere", Mitsuba: an envmap of it), no air between cloud and camera
        # (aerial_perspective off: Mitsuba has none), 26 sky elements -> mitsuba_cumulus_atmosphere.csv
    python experiments/mitsuba_cumulus.py 8 128 atmosphere NAME   # -> docs/data/NAME.csv instead

cloudfit runs on THREADS torch threads (environment, default 1), each method once to warm up and
then timed; for the ordinates also forward + backward (gradients of the image sum in the
extinction scale and g); the ordinates with the sweep's quadratic stencil (the default) and, at n = 4
and 6, with the bilinear one ("linear"). model_error = sqrt(block_rel_rmse^2 - mitsuba_block_noise^2) on 4x4
blocks, pixel_model_error the same per pixel (alpha > 0.5). Mitsuba's speed is measured in the same
run (one more pass of the same spp, mitsuba_pass_seconds_now; its threads: all cores), and
mitsuba_seconds_at_equal_pixel_error = that pass time x passes x (mitsuba_pixel_noise /
pixel_model_error)^2: the time Mitsuba needs for a per-pixel noise equal to the method's per-pixel
model error (noise falls as 1/sqrt(spp)).
"""

from __future__ import annotations

import csv
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cloudfit.mitsuba_export import mitsuba_module, render_mitsuba  # noqa: E402
from cloudfit.presets import preset  # noqa: E402
from cloudfit.scene import build_scene, parse_scene  # noqa: E402
from forward.lights import ConstantSky  # noqa: E402
from forward.render import render  # noqa: E402

OUT = ROOT / "docs" / "data" / "mitsuba_cumulus.csv"


def blocks(img, b=4):
    H, W = img.shape[0] // b * b, img.shape[1] // b * b
    return img[:H, :W].reshape(H // b, b, W // b, b, -1).mean(axis=(1, 3))


def main() -> None:
    passes = int(sys.argv[1]) if len(sys.argv) > 1 else 4
    spp = int(sys.argv[2]) if len(sys.argv) > 2 else 128
    mode = sys.argv[3] if len(sys.argv) > 3 else "sun"
    if mode not in ("sun", "sky", "atmosphere"):
        raise SystemExit(f"mitsuba_cumulus.py: the third argument must be sun, sky or atmosphere, got {mode!r}")
    with_sky = mode != "sun"
    threads = int(os.environ.get("THREADS", "1"))
    torch.set_num_threads(threads)
    cfg = preset("cumulus")
    if mode == "atmosphere":
        cfg["sky"] = {"model": "atmosphere"}
        cfg["render"] = dict(cfg.get("render", {}), aerial_perspective=False)
    sc = build_scene(parse_scene(cfg))
    sky = sc.sky if with_sky else ConstantSky(torch.zeros(3, dtype=sc.density.values.dtype))
    mi = mitsuba_module()
    variant = mi.variant()
    suffix = {"sun": "", "sky": "_sky", "atmosphere": "_atmosphere"}[mode]
    cache = ROOT / "out" / f"mitsuba_cumulus_{passes}x{spp}{suffix}.npz"
    if cache.is_file():  # the reference of an earlier run (same scene, passes and spp)
        z = np.load(cache)
        runs, t_mi = list(z["runs"]), float(z["seconds"])
    else:
        t0 = time.perf_counter()
        runs = [render_mitsuba(sc.density, sc.medium, sc.sun, sky, sc.camera, spp=spp, seed=1000 + k) for k in range(passes)]
        t_mi = time.perf_counter() - t0
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cache, runs=np.stack(runs), seconds=t_mi)
    ref = np.mean(runs, 0)
    # Mitsuba's speed now, side by side with cloudfit's renders below: one more pass of the same spp
    t0 = time.perf_counter()
    render_mitsuba(sc.density, sc.medium, sc.sun, sky, sc.camera, spp=spp, seed=999)
    t_pass = time.perf_counter() - t0
    alpha = None
    rows = []
    ordinates = (4, 5, 6, 8) if with_sky else (4, 6, 8)  # n = 5: the cheapest that may meet the sky's targets
    # the sweep's default (quadratic) stencil, and the bilinear one it replaced at n = 4 and 6
    for method, n, interpolation in [("none", 0, ""), ("diffusion", 0, ""), ("reference_pattern+diffusion", 0, "")] + [
            ("discrete_ordinates", k, "quadratic") for k in ordinates] + [
            ("discrete_ordinates", k, "linear") for k in (4, 6)]:
        st = dataclasses.replace(sc.settings, multiple_scattering=method, ordinates_n=max(n, 2),
                                 sky_elements=26 if with_sky else 0, ordinates_interpolation=interpolation or "quadratic")
        render(sc.density, sc.medium, sc.sun, sky, sc.camera, st)  # warm-up
        t = time.perf_counter()
        res = render(sc.density, sc.medium, sc.sun, sky, sc.camera, st)
        dt = time.perf_counter() - t
        fwd_bwd = None
        if method == "discrete_ordinates" and n <= 6 and interpolation == "quadratic":
            ext = torch.as_tensor(sc.medium.extinction_scale).clone().requires_grad_(True)
            g = torch.as_tensor(sc.medium.g).clone().requires_grad_(True)
            t = time.perf_counter()
            out = render(sc.density, dataclasses.replace(sc.medium, extinction_scale=ext, g=g), sc.sun, sky, sc.camera, st)
            out.radiance.sum().backward()
            fwd_bwd = round(time.perf_counter() - t, 2)
        img = res.radiance.detach().double().numpy()
        if alpha is None:
            alpha = res.alpha.detach().numpy()
        pixels = alpha > 0.5
        po, pm = img[pixels], ref[pixels]
        noise_px = float(np.sqrt((np.stack(runs)[:, pixels].var(0, ddof=1) / passes).mean()) / pm.mean())
        rmse_px = float(np.sqrt(((po - pm) ** 2).mean()) / pm.mean())
        model_px = float(np.sqrt(max(rmse_px**2 - noise_px**2, 0.0)))
        # Mitsuba's time for a per-pixel noise equal to this method's per-pixel model error
        mitsuba_equal = t_pass * passes * (noise_px / model_px) ** 2 if model_px > 0 else float("inf")
        cloud = blocks(alpha[..., None])[..., 0] > 0.5
        bo, bm = blocks(img)[cloud], blocks(ref)[cloud]
        pass_blocks = np.stack([blocks(r)[cloud] for r in runs])
        noise = float(np.sqrt((pass_blocks.var(0, ddof=1) / passes).mean()) / bm.mean())
        rmse = float(np.sqrt(((bo - bm) ** 2).mean()) / bm.mean())
        label = method if n == 0 else f"discrete_ordinates n={n}" + (" linear" if interpolation == "linear" else "")
        rows.append(dict(method=label, seconds=round(dt, 2),
                         forward_backward_seconds=fwd_bwd, threads=threads,
                         mean_bias=round(float(bo.mean() / bm.mean() - 1), 4),
                         block_rel_rmse=round(rmse, 4), model_error=round(float(np.sqrt(max(rmse**2 - noise**2, 0.0))), 4),
                         mitsuba_block_noise=round(noise, 4), pixel_rel_rmse=round(rmse_px, 4),
                         mitsuba_pixel_noise=round(noise_px, 4), pixel_model_error=round(model_px, 4),
                         mitsuba_seconds_at_equal_pixel_error=round(mitsuba_equal, 1),
                         speedup_at_equal_pixel_error=round(mitsuba_equal / dt, 1), mitsuba_pass_seconds_now=round(t_pass, 1),
                         mitsuba_spp=spp * passes,
                         mitsuba_seconds=round(t_mi, 1), mitsuba_variant=variant))
        print(rows[-1], flush=True)
    out = OUT.with_name(sys.argv[4] + ".csv" if len(sys.argv) > 4 else f"mitsuba_cumulus{suffix}.csv")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    main()
