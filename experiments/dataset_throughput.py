"""Throughput of ``cloudfit generate`` at 128 x 128 px: samples per minute vs worker processes, and
where the time goes (grow, voxelise, ray hull, render, encode, commit). Writes docs/data/dataset_throughput.csv.

    OMP_NUM_THREADS=1 python experiments/dataset_throughput.py            # full (~10 min on 2 cores)
    OMP_NUM_THREADS=1 python experiments/dataset_throughput.py --quick    # a minute

Each row is one fresh ``generate`` run into a temporary directory. ``wall`` includes starting the
worker processes (each imports torch: ~2-4 s); ``steady`` is the rate between the first and the last
commit once every worker has delivered its first sample. Stage times are per sample, summed over the
workers (CPU-seconds of each stage). The 1-minute load average before each run is recorded because
the machine may be shared.
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cloudfit.dataset import default_workers, generate, load_config  # noqa: E402

SCENARIOS = {
    # name: (overrides, samples per run)
    "default@128 (res 48, diffusion)": ({"render.multiple_scattering": "diffusion"}, 100),
    "single scattering@128 (res 48)": ({"render.multiple_scattering": "none"}, 100),
    "auto@128 (res 64)": ({"render.multiple_scattering": "auto", "cloud.resolution": 64}, 20),
    "diffusion@128 (res 96, mc 64)": ({"render.multiple_scattering": "diffusion", "cloud.resolution": 96,
                                       "cloud.mc_resolution": 64}, 20),
}


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def run_one(name: str, overrides: dict, n: int, workers: int, repeat: int = 0) -> dict:
    cfg = load_config(None, {**overrides, "camera.width": 128, "camera.height": 128, "dataset.num_samples": n,
                             "dataset.seed": 2024})
    stamps: list[float] = []
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="cf-throughput-") as tmp:
        t0 = time.perf_counter()
        rep = generate(cfg, Path(tmp) / "ds", workers=workers, progress=False,
                       on_sample=lambda s: stamps.append(time.perf_counter()))
        wall = time.perf_counter() - t0
    steady = float("nan")
    if len(stamps) > workers + 1:
        k = workers - 1  # the commit by which every worker has delivered once (roughly)
        steady = 60.0 * (len(stamps) - 1 - k) / (stamps[-1] - stamps[k])
    stages = {k: v / n for k, v in rep.stage_seconds.items()}
    row = {"scenario": name, "repeat": repeat, "width": 128, "height": 128, "resolution": cfg.cloud.resolution,
           "multiple_scattering": cfg.render.multiple_scattering.to_toml(), "workers": workers, "samples": n,
           "wall_s": round(wall, 2), "first_sample_s": round(stamps[0] - t0, 2),
           "samples_per_min_wall": round(60.0 * n / wall, 1), "samples_per_min_steady": round(steady, 1),
           **{f"{k}_s_per_sample": round(stages.get(k, 0.0), 4)
              for k in ("grow", "voxelise", "ray_hull", "render", "encode", "commit")},
           "loadavg_1min_before": round(load, 2), "cpus": os.cpu_count(), "cpu": cpu_name()}
    print(", ".join(f"{k}={v}" for k, v in row.items() if k not in ("cpu",)), flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer samples and scenarios")
    ap.add_argument("--workers", type=int, nargs="*", default=None, help="worker counts (default 1 .. CPUs + 1)")
    ap.add_argument("--repeats", type=int, default=2, help="runs of each (scenario, workers); the machine may be shared")
    ap.add_argument("--out", default=str(ROOT / "docs" / "data" / "dataset_throughput.csv"))
    args = ap.parse_args()
    workers = args.workers or list(range(1, default_workers() + 2))
    rows = []
    for rep in range(1 if args.quick else args.repeats):
        for name, (overrides, n) in SCENARIOS.items():
            if args.quick and not name.startswith("default"):
                continue
            for w in workers:
                rows.append(run_one(name, overrides, max(4, n // 8) if args.quick else n, w, rep))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    shutil.move(tmp, out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
