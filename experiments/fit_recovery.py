"""Acceptance run of issue 6: parameter recovery on renders.

10 random clouds of 5-20 metaballs (``cloudfit.fit.targets.random_cloud_scene``, seeds 3000-3009,
never used while tuning the fitter) rendered at 128x128 with a known camera and sun (single
scattering, metaball grid of 64 voxels, step 0.5 voxel); each is fitted from an initialisation built
from the target image alone (cloud mask -> distance transform -> balls; g and albedo start at the
options' defaults, not at the truth), with a 120 s time limit per fit. Success: image relative
RMSE < 1 % and |g - g_true| < 0.02. Writes docs/data/fit_recovery.csv (with ``--albedo-known``,
the variant where the albedo is held at its true value: docs/data/fit_recovery_albedo_known.csv).

    OMP_NUM_THREADS=1 python experiments/fit_recovery.py [--seeds 3000-3009] [--set key=value ...]
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from cloudfit.fit import FitOptions, fit, random_cloud_scene, render_scene_target  # noqa: E402

FIELDS = ["seed", "true_balls", "fit_balls", "image_rel_rmse", "cloud_rel_rmse", "ssim", "g_true", "g_fit", "g_error",
          "g_sigma", "albedo_true", "albedo_fit", "albedo_sigma", "time_s", "cpu_s", "iterations", "status", "pass_rmse",
          "pass_g", "pass"]


def parse_seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in text.split(",")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="3000-3009")
    ap.add_argument("--time-limit", type=float, default=120.0)
    ap.add_argument("--set", action="append", default=[], help="fit option override key=value")
    ap.add_argument("--out", default=str(ROOT / "docs" / "data" / "fit_recovery.csv"))
    ap.add_argument("--keep", help="directory for each fit's outputs (optional)")
    ap.add_argument("--multiple-scattering", default="none",
                    help="render.multiple_scattering of the targets (and so of the fits), e.g. diffusion")
    ap.add_argument("--albedo-known", action="store_true",
                    help="variant: the albedo is held at the truth (not free); g and the balls are fitted")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    opts = FitOptions(time_limit_s=args.time_limit).with_overrides(args.set)
    rows = []
    out = Path(args.out)
    if args.albedo_known and args.out == ap.get_default("out"):
        out = out.with_name("fit_recovery_albedo_known.csv")
    out.parent.mkdir(parents=True, exist_ok=True)
    for seed in parse_seeds(args.seeds):
        scene = random_cloud_scene(seed, size=128, resolution=64, multiple_scattering=args.multiple_scattering)
        target = render_scene_target(scene, name=f"random{seed}")
        run_opts = opts
        if args.albedo_known:
            free = [g for g in opts.free_groups("render") if g != "albedo"]
            run_opts = FitOptions.from_dict({"free": free, "albedo_init": min(target.truth["albedo"], 0.9999)}, base=opts)
        t0, c0 = time.perf_counter(), time.process_time()
        res = fit(target, run_opts, outdir=(Path(args.keep) / f"seed{seed}") if args.keep else None, progress=False)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        m = res.metrics
        g_fit = float(res.state.g) if res.state is not None else float("nan")
        a_fit = float(res.state.albedo) if res.state is not None else float("nan")
        row = dict(seed=seed, true_balls=target.truth["n_balls"], fit_balls=res.num_balls,
                   image_rel_rmse=m.get("image_rel_rmse"), cloud_rel_rmse=m.get("cloud_rel_rmse"), ssim=m.get("ssim"),
                   g_true=target.truth["g"], g_fit=g_fit, g_error=g_fit - target.truth["g"],
                   g_sigma=res.uncertainty.get("g", {}).get("sigma"), albedo_true=target.truth["albedo"],
                   albedo_fit=a_fit, albedo_sigma=res.uncertainty.get("albedo", {}).get("sigma"), time_s=dt, cpu_s=cpu,
                   iterations=res.iterations, status=res.status.name)
        row["pass_rmse"] = bool(row["image_rel_rmse"] is not None and row["image_rel_rmse"] < 0.01)
        row["pass_g"] = bool(abs(row["g_error"]) < 0.02)
        row["pass"] = row["pass_rmse"] and row["pass_g"] and dt <= args.time_limit
        rows.append(row)
        print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
        with open(out, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=FIELDS)
            w.writeheader()
            for r in rows:
                w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    n_pass = sum(r["pass"] for r in rows)
    print(f"passed {n_pass}/{len(rows)} (rmse {sum(r['pass_rmse'] for r in rows)}, g {sum(r['pass_g'] for r in rows)}); "
          f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
