"""How well does ``multiple_scattering = "auto"`` estimate the error it chooses by?

The cumulus preset (96 x 81 x 89 voxels, 128^2 px, CS g 0.85, albedo 0.99) under the sun only and
under sun + the preset's constant sky (26 sky elements for the element methods), rendered by every
candidate of ``forward.auto`` at full size; each candidate's *measured* error against Mitsuba 3
volpath (the passes cached in out/ by experiments/mitsuba_cumulus.py, 8 x 128 spp; 4x4-pixel blocks
with alpha > 0.5; "model error" = sqrt(RMSE^2 - Mitsuba's own block noise^2)) next to the errors the
estimators predict:

* ``auto``: what ``forward.auto.choose_settings`` estimates (ordinates n = 2 at ms_downsample 2 d
  and d, n = 4 at d; errors ~ 1/n in angle and ~ h in space);
* ``full_2_4`` / ``full_4_6``: Richardson limits (error ~ 1/n) of two ordinates solves on the
  scene's grid alone (no spatial term), L = I_b + a (I_b - I_a) / (b - a), with the error of a finer
  n predicted as e(b) b / n.

    OMP_NUM_THREADS=1 python experiments/auto_tolerance.py [sun|sky] -> docs/data/auto_tolerance_<case>.csv
"""

from __future__ import annotations

import csv
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cloudfit.presets import preset  # noqa: E402
from cloudfit.scene import build_scene, parse_scene  # noqa: E402
from forward.auto import candidates, choose_settings  # noqa: E402
from forward.lights import ConstantSky  # noqa: E402
from forward.render import render  # noqa: E402


def blocks(img, b=4):
    H, W = img.shape[0] // b * b, img.shape[1] // b * b
    return img[:H, :W].reshape(H // b, b, W // b, b, -1).mean(axis=(1, 3))


def block_error(img, ref, cloud):
    bi, br = blocks(img)[cloud], blocks(ref)[cloud]
    return float(np.sqrt(((bi - br) ** 2).mean()) / br.mean()), float(bi.mean() / br.mean() - 1)


def main() -> None:
    case = sys.argv[1] if len(sys.argv) > 1 else "sun"
    torch.set_num_threads(1)
    sc = build_scene(parse_scene(preset("cumulus")))
    with_sky = case == "sky"
    sky = sc.sky if with_sky else ConstantSky(torch.zeros(3, dtype=sc.density.values.dtype))
    cache = ROOT / "out" / f"mitsuba_cumulus_8x128{'_sky' if with_sky else ''}.npz"
    if not cache.is_file():
        sys.exit(f"{cache} is missing: run experiments/mitsuba_cumulus.py 8 128{' sky' if with_sky else ''} first")
    z = np.load(cache)
    runs = z["runs"]
    ref = runs.mean(0)
    base = dataclasses.replace(sc.settings, sky_elements=26 if with_sky else 0)
    images, seconds = {}, {}
    alpha = None
    for label, method, n in candidates():
        st = dataclasses.replace(base, multiple_scattering=method, ordinates_n=n)
        t = time.perf_counter()
        res = render(sc.density, sc.medium, sc.sun, sky, sc.camera, st)
        seconds[label] = time.perf_counter() - t
        images[label] = res.radiance.detach().double().numpy()
        alpha = res.alpha.detach().numpy() if alpha is None else alpha
        print(label, f"{seconds[label]:.1f} s", flush=True)
    cloud = blocks(alpha[..., None])[..., 0] > 0.5
    pass_blocks = np.stack([blocks(r)[cloud] for r in runs])
    noise = float(np.sqrt((pass_blocks.var(0, ddof=1) / len(runs)).mean()) / blocks(ref)[cloud].mean())

    def richardson(a: int, b: int):
        ia, ib = images[f"discrete_ordinates n={a}"], images[f"discrete_ordinates n={b}"]
        return ib + a / (b - a) * (ib - ia), b

    estimates: dict[str, dict[str, float]] = {}
    for name, (limit, finest) in {"full_2_4": richardson(2, 4), "full_4_6": richardson(4, 6)}.items():
        est = {}
        for label, _, n in candidates():
            if label.startswith("discrete_ordinates") and n > finest:
                est[label] = est[f"discrete_ordinates n={finest}"] * finest / n
            else:
                est[label] = block_error(images[label], limit, cloud)[0]
        estimates[name] = est
    t = time.perf_counter()
    st = dataclasses.replace(base, multiple_scattering="auto", tolerance=1e-4)
    _, report, _ = choose_settings(sc.density, sc.medium, sc.sun, sky, sc.camera, st)
    preview_seconds = time.perf_counter() - t
    estimates["auto"] = report["estimated_error"]
    rows = []
    for label, _, _ in candidates():
        err, bias = block_error(images[label], ref, cloud)
        rows.append(dict(case=case, method=label, seconds=round(seconds[label], 2), mean_bias=round(bias, 4),
                         block_rel_rmse=round(err, 4), model_error=round(float(np.sqrt(max(err**2 - noise**2, 0.0))), 4),
                         mitsuba_block_noise=round(noise, 4),
                         **{f"est_{k}": round(v[label], 4) if label in v else "" for k, v in estimates.items()}))
    label = f"auto (all candidates; spatial {report['spatial_error']})"
    rows.append(dict(case=case, method=label, seconds=round(preview_seconds, 2)))
    out = ROOT / "docs" / "data" / f"auto_tolerance_{case}.csv"
    with open(out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {out}")
    for r in rows:
        print(r)


if __name__ == "__main__":
    main()
