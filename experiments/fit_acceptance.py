"""Fits judged on targets another renderer made: the acceptance set of
experiments/acceptance_targets.py (Mitsuba 3 volpath), fitted with ``cloudfit fit``'s defaults (the
full model: diffusion for orders >= 2 and 6 sky elements; the water-cloud priors; uncertainties from
the Laplace posterior with block-correlated noise), single view, g free.

Per target: recovered optical thickness along the view, g, log10(1 - albedo) with their sigmas and
whether the truth lies within 2 sigma; the fit's cloud relative RMSE against the target's own noise
floor, both per pixel and on 4x4-pixel blocks (the floor from the two independent Mitsuba halves:
RMS((a - b) / 2) / RMS(target), the noise of their mean); balls; time. Summary: coverage of every
reported parameter. Fits are resumable: a finished target's row is kept in out/acceptance/<seed>/.

    python experiments/fit_acceptance.py [seed ...]       # fit (default: every target made)
    python experiments/fit_acceptance.py --table          # collect -> docs/data/fit_acceptance.csv
    python experiments/fit_acceptance.py --defaults [seed ...]  # today's FitOptions() defaults
                                                          # -> fit_defaults/, fit_acceptance_defaults.csv
    python experiments/fit_acceptance.py --do [seed ...]  # variant: diffusion in the coarse stages, discrete
                                                          # ordinates (n = 2) at full size -> fit_do/, fit_acceptance_do.csv
    python experiments/fit_acceptance.py --model-error    # variant: model_error = 0.15 (a free gain with that
                                                          # prior) -> fit_model_error/, fit_acceptance_model_error.csv

One torch thread per process (run two processes for two cores).
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cloudfit.fit import FitOptions, fit, load_target  # noqa: E402

SET = ROOT / "out" / "acceptance"
OUT = ROOT / "docs" / "data" / "fit_acceptance.csv"


def blocks(img, b=4):
    H, W = img.shape[0] // b * b, img.shape[1] // b * b
    return img[:H, :W].reshape(H // b, b, W // b, b, -1).mean(axis=(1, 3))


def rms(x):
    return float(np.sqrt(np.mean(np.asarray(x) ** 2)))


def rel_rmse(x, ref):
    return float(np.sqrt(np.mean((x - ref) ** 2)) / max(np.sqrt(np.mean(ref ** 2)), 1e-30))


def fit_one(d: Path, options: FitOptions, sub: str = "fit") -> None:
    target = load_target(d / "target.exr", scene=d / "scene.toml")
    if not (d / sub / "report.json").is_file() or (d / sub / "checkpoint.pt").is_file():
        fit(target, options, outdir=d / sub, resume=True, progress=False)
    row = score(d, sub)
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)


def score(d: Path, sub: str = "fit") -> dict:
    """The row of a fitted target, from its outputs (fit/report.json, fit/fit.exr)."""
    from cloudfit.imageio import read_exr

    truth = json.loads((d / "truth.json").read_text())
    target = load_target(d / "target.exr", scene=d / "scene.toml")
    rep = json.loads((d / sub / "report.json").read_text())
    fit_img = read_exr(d / sub / "fit.exr")["RGB"].astype(np.float64)
    halves = np.load(d / "halves.npz")
    a, b = halves["a"], halves["b"]
    img = target.image
    cloud = target.alpha > 0.5 if target.alpha is not None else target.cloud
    cb = blocks(cloud[..., None].astype(float))[..., 0] > 0.99
    row = dict(seed=truth["seed"], phase=truth["phase"], geometry=truth["geometry"], sky=truth["sky"],
               tau_true=truth["optical_thickness"], g_true=truth["g"],
               log10_1ma_true=float(np.log10(truth["one_minus_albedo"])), status=rep["status"],
               balls=rep["balls"], true_balls=truth["n_balls"], time_s=rep["time_s"])
    u = rep["parameters"]
    for key, name, true in (("optical_thickness", "tau", truth["optical_thickness"]), ("g", "g", truth["g"]),
                            ("log10_one_minus_albedo", "log10_1ma", row["log10_1ma_true"])):
        p = u.get(key, {})
        v, s = p.get("value", float("nan")), p.get("sigma", float("nan"))
        row[f"{name}_fit"], row[f"{name}_sigma"] = v, s
        row[f"{name}_sigma_iid"] = p.get("sigma_iid", float("nan"))
        row[f"{name}_covered"] = bool(abs(v - true) <= 2 * s) if np.isfinite(v) and np.isfinite(s) else False
    row["tau_rel_error"] = row["tau_fit"] / row["tau_true"] - 1.0
    meta = rep.get("uncertainty_method", {})
    det = meta.get("determination", {})
    row["g_statement"] = det.get("g", {}).get("statement", "")
    row["g_information"] = det.get("g", {}).get("information_fraction", float("nan"))
    row["corr_g_tau"] = meta.get("correlations", {}).get("g~optical_thickness", float("nan"))
    noise = 0.5 * (a - b)
    row["cloud_rel_rmse_px"] = rel_rmse(fit_img[cloud], img[cloud])
    row["noise_floor_px"] = rms(noise[cloud]) / rms(img[cloud])
    B, Bn, Bf = blocks(img), blocks(noise), blocks(fit_img)
    row["cloud_rel_rmse_4x4"] = rel_rmse(Bf[cb], B[cb])
    row["noise_floor_4x4"] = rms(Bn[cb]) / rms(B[cb])
    row["rmse_over_floor_4x4"] = row["cloud_rel_rmse_4x4"] / max(row["noise_floor_4x4"], 1e-30)
    # the fit's own error with the target's noise subtracted in quadrature (blocks)
    row["model_error_4x4"] = float(np.sqrt(max(row["cloud_rel_rmse_4x4"] ** 2 - row["noise_floor_4x4"] ** 2, 0.0)))
    row["mean_bias"] = float(fit_img[cloud].mean() / img[cloud].mean() - 1.0)
    (d / f"acceptance_row_{sub}.json").write_text(json.dumps(row, indent=1))
    return row


def table(sub: str = "fit") -> None:
    reports = sorted(SET.glob(f"seed*/{sub}/report.json"), key=lambda p: int(p.parent.parent.name[4:]))
    rows = [score(p.parent.parent, sub) for p in reports if not (p.parent / "checkpoint.pt").is_file()]
    out = OUT if sub == "fit" else OUT.with_name(f"fit_acceptance_{sub[4:]}.csv")
    if not rows:
        print("no fitted targets")
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.5g}" if isinstance(v, float) else v) for k, v in r.items()})
    n = len(rows)
    print("| seed | light | sky | phase | tau true | tau fit +- sigma | g true | g fit +- sigma | g: image's information | "
          "log10(1-a) true / fit | cloud RMSE 4x4 / noise floor | mean bias | balls (true) | time s |")
    print("|" + "---|" * 14)
    for r in rows:
        print(f"| {r['seed']} | {r['geometry']} | {r['sky']} | {'HG' if r['phase'].startswith('hen') else 'CS'} | "
              f"{r['tau_true']:.1f} | {r['tau_fit']:.1f} +- {r['tau_sigma']:.1f}{'' if r['tau_covered'] else ' (x)'} | "
              f"{r['g_true']:.3f} | {r['g_fit']:.3f} +- {r['g_sigma']:.3f}{'' if r['g_covered'] else ' (x)'} | "
              f"{r['g_information']:.2f} | {r['log10_1ma_true']:.2f} / {r['log10_1ma_fit']:.2f} | "
              f"{r['cloud_rel_rmse_4x4']:.1%} / {r['noise_floor_4x4']:.1%} | {r['mean_bias']:+.1%} | "
              f"{r['balls']} ({r['true_balls']}) | {r['time_s']:.0f} |")
    for name in ("tau", "g", "log10_1ma"):
        cov = np.mean([r[f"{name}_covered"] for r in rows])
        iid = np.mean([abs(r[f"{name}_fit"] - r[f"{name}_true"]) <= 2 * r[f"{name}_sigma_iid"] for r in rows])
        print(f"{name}: 2-sigma coverage {cov:.0%} of {n} (with sigma_iid, independent residuals: {iid:.0%})")
    print(f"tau within 10 %: {sum(abs(r['tau_rel_error']) < 0.1 for r in rows)}/{n}; "
          f"cloud RMSE (4x4 blocks) within 1.5x the noise floor: {sum(r['rmse_over_floor_4x4'] <= 1.5 for r in rows)}/{n}; "
          f"|g error| < 0.03: {sum(abs(r['g_fit'] - r['g_true']) < 0.03 for r in rows)}/{n}")


def main() -> None:
    variant = "--do" in sys.argv
    defaults = "--defaults" in sys.argv
    sub = ("fit_defaults" if defaults else "fit_do" if variant else
           "fit_model_error" if "--model-error" in sys.argv else "fit")
    if "--table" in sys.argv:
        table(sub)
        return
    torch.set_num_threads(1)
    seeds = [int(a) for a in sys.argv[1:] if not a.startswith("--")] or sorted(
        int(p.name[4:]) for p in SET.glob("seed*") if (p / "truth.json").is_file())
    # the targets' own per-pixel noise at 32 spp is 30-60 %: poor_fit's 50 % threshold is for photos
    if defaults:
        opts = FitOptions(time_limit_s=1800, poor_fit_rmse=0.0)
    else:  # the first wave's table and its variants: diffusion in the coarse stages
        opts = FitOptions(time_limit_s=1800, poor_fit_rmse=0.0, ms_method="diffusion",
                          final_ms_method="discrete_ordinates" if variant else "same",  # the table: "same"
                          model_error=0.15 if sub == "fit_model_error" else 0.0)
    for s in seeds:
        d = SET / f"seed{s}"
        if not (d / "truth.json").is_file():
            continue
        fit_one(d, opts, sub)


if __name__ == "__main__":
    main()
