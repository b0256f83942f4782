"""Is ``auto``'s error estimate right on 3-D clouds other than the cumulus preset?

``forward.auto.choose_settings`` estimates each candidate's relative RMSE per cloud pixel from three
ordinates solves of the scene itself (n = 2 on the multiple-scattering grid and on one twice as
coarse, n = 4; errors ~ 1/n in angle and ~ h in space). experiments/auto_tolerance.py checked it on
the cumulus preset only (two cases: 1.7-3.1x the measured error, i.e. conservative). Here it is
checked on every Mitsuba 3 volpath target in this checkout whose true cloud is known:

* the single-view acceptance set (experiments/acceptance_targets.py, ``out/acceptance``: 10 random
  clouds, 64^2 px, front / side / back light, dim and bright constant skies, 2 x 16 spp);
* the three-view g targets (experiments/fit_multiview_g.py, ``out/multiview_g``: 48^2 px, each cloud
  seen front-lit, from the side and towards the sun, 2 x 32 or 2 x 128 spp).

Per cloud and view, every candidate of ``forward.auto.candidates`` up to n = 6 is rendered with the
scene's own settings otherwise (ms_downsample 2, the quadratic sweep, 6 sky elements for the element
methods), and its *measured* model error is taken against the Mitsuba image on 4x4-pixel blocks with
alpha > 0.5: sqrt(max(RMSE^2 - floor^2, 0)) / the blocks' mean, with the floor the target's own noise
from its two independent halves (RMS((a - b) / 2) on the blocks: the noise of their mean). The
estimate is ``auto``'s (tolerance 1e-4, so that it reports every candidate; n = 8 predicted).
``estimated_margin1`` is the ordinates' estimate with the spatial term as |B - A| (``SPATIAL_SAFETY``
1, as before 2026-12-24), ``spatial_difference`` that |B - A|. A ratio estimate / measured >= 1 is
conservative; where the floor is larger than the model error the measurement says only "below the
floor" (flagged ``resolved = 0``: model error < floor / 2).

    OMP_NUM_THREADS=1 python experiments/auto_calibration.py [acceptance|multiview ...]
        -> docs/data/auto_calibration.csv (rows merged by set, seed, view, candidate)
    python experiments/auto_calibration.py summary
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cloudfit.fsutil import atomic_path  # noqa: E402
from cloudfit.imageio import read_exr  # noqa: E402
from cloudfit.scene import build_scene, parse_scene  # noqa: E402
from forward.auto import SPATIAL_SAFETY, candidates, choose_settings  # noqa: E402
from forward.render import render  # noqa: E402

OUT = ROOT / "docs" / "data" / "auto_calibration.csv"
SETS = {"acceptance": ROOT / "out" / "acceptance", "multiview": ROOT / "out" / "multiview_g"}
MAX_N = 6  # candidates rendered; n = 8 only predicted (auto predicts it too)


def blocks(img: np.ndarray, b: int = 4) -> np.ndarray:
    H, W = img.shape[0] // b * b, img.shape[1] // b * b
    return img[:H, :W].reshape(H // b, b, W // b, b, -1).mean(axis=(1, 3))


def views_of(name: str) -> list[tuple[int, int, Path, Path, dict]]:
    """(seed, view, Mitsuba image, its halves, scene dict) of every target of a set."""
    out = []
    for d in sorted(SETS[name].glob("seed*"), key=lambda p: int(p.name[4:])):
        if not (d / "scene.toml").is_file():
            continue
        sd = tomllib.loads((d / "scene.toml").read_text())
        seed = int(d.name[4:])
        if name == "acceptance":
            if (d / "target.exr").is_file():
                out.append((seed, 0, d / "target.exr", d / "halves.npz", sd))
        else:
            for v in range(len(sd.get("camera", [])) if isinstance(sd.get("camera"), list) else 1):
                if (d / f"view{v}.exr").is_file():
                    out.append((seed, v, d / f"view{v}.exr", d / f"halves{v}.npz", sd))
    return out


def calibrate(name: str, seed: int, view: int, image: Path, halves: Path, sd: dict) -> list[dict]:
    cfg = parse_scene(sd)
    st = build_scene(cfg.view(view) if cfg.num_views > 1 else cfg)
    ref = read_exr(image)["RGB"].astype(np.float64)
    hz = np.load(halves)
    noise_img = 0.5 * (hz["a"] - hz["b"])
    base = dataclasses.replace(st.settings, sky_elements=6)
    images, seconds, alpha = {}, {}, None
    for label, method, n in candidates():
        if method == "discrete_ordinates" and n > MAX_N:
            continue
        s = dataclasses.replace(base, multiple_scattering=method, ordinates_n=n)
        t = time.perf_counter()
        with torch.no_grad():
            res = render(st.density, st.medium, st.sun, st.sky, st.camera, s, st.ray_hull())
        seconds[label] = time.perf_counter() - t
        images[label] = res.radiance.double().numpy()
        alpha = res.alpha.double().numpy() if alpha is None else alpha
    assert alpha is not None
    cloud = blocks(alpha[..., None])[..., 0] > 0.5
    B_ref = blocks(ref)[cloud]
    mean = float(B_ref.mean())
    floor = float(np.sqrt((blocks(noise_img)[cloud] ** 2).mean())) / mean
    t = time.perf_counter()
    with torch.no_grad():
        _, report, _ = choose_settings(st.density, st.medium, st.sun, st.sky, st.camera,
                                       dataclasses.replace(base, multiple_scattering="auto", tolerance=1e-4),
                                       st.ray_hull())
    choose_s = time.perf_counter() - t
    est = report["estimated_error"]
    spatial = report["spatial_error"]  # None where the coarser grid is out of range (not estimated)
    difference = float(spatial) / SPATIAL_SAFETY if spatial is not None else None  # |B - A|
    rows = []
    for label, method, _ in candidates():
        row = dict(set=name, seed=seed, view=view, candidate=label, cloud_blocks=int(cloud.sum()),
                   estimated=round(float(est[label]), 4) if label in est else "",
                   spatial_estimated=int(bool(report["spatial_estimated"])), spatial_safety=SPATIAL_SAFETY,
                   spatial_estimate=round(float(spatial), 4) if spatial is not None else "",
                   spatial_difference=round(difference, 4) if difference is not None else "",
                   floor=round(floor, 4), choose_seconds=round(choose_s, 2))
        if method == "discrete_ordinates" and label in est and difference is not None:
            # the same estimate with the spatial term as |B - A| (the margin 1), for the comparison
            e = float(est[label])
            row["estimated_margin1"] = round(math.sqrt(max(e * e - spatial ** 2, 0.0) + difference ** 2), 4)
        if label in images:
            Bi = blocks(images[label])[cloud]
            rmse = float(np.sqrt(((Bi - B_ref) ** 2).mean())) / mean
            model = float(np.sqrt(max(rmse ** 2 - floor ** 2, 0.0)))
            row.update(block_rmse=round(rmse, 4), model_error=round(model, 4), bias=round(float(Bi.mean()) / mean - 1, 4),
                       resolved=int(model >= 0.5 * floor), seconds=round(seconds[label], 2))
            if label in est and model > 0:
                row["ratio"] = round(float(est[label]) / model, 3)
        rows.append(row)
    return rows


def merge(rows: list[dict]) -> None:
    key = lambda r: (r["set"], str(r["seed"]), str(r["view"]), r["candidate"])  # noqa: E731
    old = {}
    if OUT.is_file():
        with open(OUT, newline="") as f:
            old = {key(r): r for r in csv.DictReader(f)}
    old.update({key(r): r for r in rows})
    fields = ["set", "seed", "view", "candidate", "cloud_blocks", "estimated", "estimated_margin1", "block_rmse",
              "model_error", "floor", "resolved", "ratio", "bias", "spatial_estimated", "spatial_safety", "spatial_estimate",
              "spatial_difference", "seconds", "choose_seconds"]
    ordered = sorted(old.values(), key=lambda r: (r["set"], int(r["seed"]), int(r["view"])))
    with atomic_path(OUT) as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in ordered:
            w.writerow({k: r.get(k, "") for k in fields})


def summary() -> None:
    with open(OUT, newline="") as f:
        rows = list(csv.DictReader(f))
    print("| candidate | views | resolved | estimate / measured: median (min-max), resolved views | "
          "estimate below measured | median measured | median estimated |")
    print("|---|---|---|---|---|---|---|")
    for label, _, _n in candidates():
        rs = [r for r in rows if r["candidate"] == label and r.get("model_error")]
        if not rs:
            continue
        res = [r for r in rs if r["resolved"] == "1" and r.get("ratio")]
        ratios = np.array([float(r["ratio"]) for r in res])
        below = sum(float(r["estimated"]) < float(r["model_error"]) for r in res)
        below1 = sum(float(r["estimated_margin1"]) < float(r["model_error"]) for r in res if r.get("estimated_margin1"))
        rng = f"{np.median(ratios):.2f} ({ratios.min():.2f}-{ratios.max():.2f})" if len(ratios) else "-"
        print(f"| {label} | {len(rs)} | {len(res)} | {rng} | {below} of {len(res)} ({below1} with margin 1) | "
              f"{np.median([float(r['model_error']) for r in rs]):.1%} | "
              f"{np.median([float(r['estimated']) for r in rs if r['estimated']]):.1%} |")
    # which candidate would auto choose at 5 %, and what did it measure
    by_view: dict = {}
    for r in rows:
        by_view.setdefault((r["set"], r["seed"], r["view"]), []).append(r)
    met = chosen_ok = 0
    for rs in by_view.values():
        order = [c[0] for c in candidates()]
        rs = sorted(rs, key=lambda r: order.index(r["candidate"]))
        if rs and rs[0].get("spatial_estimated") == "0":  # auto never reports the tolerance met there
            continue
        pick = next((r for r in rs if r["estimated"] and float(r["estimated"]) <= 0.05), None)
        if pick is not None:
            met += 1
            if pick.get("model_error") and float(pick["model_error"]) <= 0.05:
                chosen_ok += 1
    print(f"auto at tolerance 0.05: a candidate estimated to meet it on {met} of {len(by_view)} views; "
          f"measured within 5 % on {chosen_ok} of those (n = 8 picks have no measurement)")


def main() -> None:
    if sys.argv[1:2] == ["summary"]:
        summary()
        return
    torch.set_num_threads(1)
    names = [a for a in sys.argv[1:] if a in SETS] or list(SETS)
    for name in names:
        for seed, view, image, halves, sd in views_of(name):
            t = time.perf_counter()
            rows = calibrate(name, seed, view, image, halves, sd)
            merge(rows)
            short = {r["candidate"]: (r["estimated"], r.get("model_error", "")) for r in rows}
            print(json.dumps(dict(set=name, seed=seed, view=view, floor=rows[0]["floor"],
                                  seconds=round(time.perf_counter() - t, 1), est_vs_measured=short)), flush=True)


if __name__ == "__main__":
    main()
