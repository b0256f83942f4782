"""Optimizer comparison: loss against wall time for every solver on the same targets.

Each solver starts from the same initialisation (built from the target image), fits the same
fixed set of balls (no grow/prune, no pyramid: one full-size stage, so only the optimizer differs)
with the same L2 loss, for a fixed wall-time budget. Times include optimistix's JIT compilation
and, for the least-squares solvers, the Jacobians (P double-vjp JVPs each). Writes
docs/img/fit_optimizers.png and docs/data/fit_optimizers.csv.

    OMP_NUM_THREADS=1 python experiments/fit_optimizers.py [--seeds 2000,2001] [--budget 90]
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from cloudfit.fit import FitOptions, fit, random_cloud_scene, render_scene_target  # noqa: E402

SOLVERS = ["adam", "lbfgs", "lm", "dogleg", "gauss_newton", "bfgs"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="2000,2001")
    ap.add_argument("--budget", type=float, default=90.0)
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--solvers", default=",".join(SOLVERS))
    ap.add_argument("--png", default=str(ROOT / "docs" / "img" / "fit_optimizers.png"))
    ap.add_argument("--csv", default=str(ROOT / "docs" / "data" / "fit_optimizers.csv"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    seeds = [int(s) for s in args.seeds.split(",")]
    solvers = args.solvers.split(",")
    curves = {}
    rows = []
    for seed in seeds:
        target = render_scene_target(random_cloud_scene(seed, size=args.size, resolution=48), name=f"random{seed}")
        for name in solvers:
            iters = 5000 if name in ("adam", "lbfgs", "bfgs") else 300
            opts = FitOptions(solver=name, final_solver=name, levels=0, iters=[iters], lr=0.03, lr_decay=0.5, prune=False,
                              grow=False, uncertainty=False, time_limit_s=args.budget, checkpoint_every=0)
            res = fit(target, opts, progress=False)
            curves[(seed, name)] = [(h["time_s"], h["loss"]) for h in res.history]
            best = min((h["loss"] for h in res.history), default=float("nan"))
            row = dict(seed=seed, solver=name, iterations=res.iterations, final_loss=res.loss, best_loss=best,
                       image_rel_rmse=res.metrics.get("image_rel_rmse"), g_error=res.metrics.get("g_error"),
                       time_s=res.time_s, status=res.status.name, solver_message=res.solver_message[:120])
            rows.append(row)
            print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
    Path(args.csv).parent.mkdir(parents=True, exist_ok=True)
    with open(args.csv, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(seeds), figsize=(5.2 * len(seeds), 3.8), squeeze=False)
    for ax, seed in zip(axes[0], seeds, strict=True):
        for name in solvers:
            c = curves.get((seed, name), [])
            if c:
                ax.semilogy([t for t, _ in c], [max(v, 1e-12) for _, v in c], label=name, lw=1.3)
        ax.set_title(f"random cloud seed {seed} ({args.size}x{args.size})", fontsize=10)
        ax.set_xlabel("wall time (s), 1 thread")
        ax.set_ylabel("loss (relative MSE)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    Path(args.png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.png, dpi=80)
    print(f"wrote {args.png} and {args.csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
