"""Does the voxel texture round fit structure or noise? A hold-out check on a kept photo fit.

From a ``fit_photos.py --keep DIR`` fit (``DIR/<stem>/report.json`` and ``fitted_scene.toml``: the
fitted metaballs, optics, sun, exposure and white balance, and the final model's settings), the
texture round (``cloudfit.fit.texture.texture_round``, the fit's options) is run again with half of
the photo's pixels held out: square blocks of ``--block`` px, chosen at random (seed 0), get loss
weight 0. Reported over the cloud pixels of the held-out blocks and of the kept ones: the cloud RMSE
of the metaballs' image and of the textured one. If the round drew noise, the held-out blocks would
not improve; if it drew the cloud's structure, they improve about as the fitted ones do (blocks of
4 px are 2 voxels of the 64-voxel grid, so a held-out block is not simply interpolated from its
neighbours' pixels).

    OMP_NUM_THREADS=1 python experiments/photo_texture_holdout.py --fits out/tex2/keep --only ccsn_Cu-N091.jpg

``--block 0`` holds nothing out (the round as the fit runs it); ``--start balls`` starts it as before
2026-12-24 (no cloud hull: every voxel outside the balls at FLOOR_OUTSIDE), ``hull`` (the default) as
the code does now; ``--iters N --time-limit 0`` fixes the round's length so that two starts compare
at equal work whatever the machine's load. Also reported: the textured cloud's alpha on the sky
pixels (median and mean: a haze over the sky shows there).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import sys
import tomllib
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cloudfit.fit import FitOptions, load_target  # noqa: E402
from cloudfit.fit.losses import LossFunction, build_levels, relative_rmse  # noqa: E402
from cloudfit.fit.params import CloudState  # noqa: E402
from cloudfit.fit.setup import build_model  # noqa: E402
from cloudfit.fit.texture import texture_round  # noqa: E402


def kept_state(keep: Path) -> tuple[CloudState, dict]:
    """The fitted CloudState (float64) and report of a kept fit."""
    rep = json.loads((keep / "report.json").read_text())
    ph = rep["physical"]
    balls = tomllib.loads((keep / "fitted_scene.toml").read_text())["density"]["metaballs"]
    d = torch.float64

    def t(v):
        return torch.tensor(float(v), dtype=d)

    state = CloudState(torch.tensor([b["centre"] for b in balls], dtype=d), torch.tensor([b["radius"] for b in balls], dtype=d),
                       torch.tensor([b["density"] for b in balls], dtype=d), t(ph["g"]), t(ph["albedo"]),
                       t(ph["extinction_scale"]), t(ph["sun_elevation_deg"]), t(ph["sun_azimuth_deg"]),
                       t(ph["exposure_stops"]), torch.tensor(ph["white_balance_log2"], dtype=d), t(ph["sky_scale"]))
    return state, rep


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--photos", default=str(ROOT.parent / "shared" / "photos"))
    ap.add_argument("--fits", required=True)
    ap.add_argument("--only", required=True, help="photo file name")
    ap.add_argument("--block", type=int, default=4)
    ap.add_argument("--smooth", type=float, default=None, help="texture_smooth (default: the fit's)")
    ap.add_argument("--start", choices=("hull", "balls"), default="hull")
    ap.add_argument("--iters", type=int, default=None, help="texture_iters (default: the fit's)")
    ap.add_argument("--time-limit", type=float, default=None, help="texture_time_limit_s (default: the fit's)")
    ap.add_argument("--csv", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    keep = Path(args.fits) / Path(args.only).stem
    state, rep = kept_state(keep)
    opts = FitOptions(**{k: v for k, v in rep["options"].items() if k in FitOptions.model_fields})
    opts = opts.replace(texture_iters=opts.texture_iters_for("photo"))
    if args.smooth is not None:
        opts = opts.replace(texture_smooth=args.smooth)
    if args.iters is not None:
        opts = opts.replace(texture_iters=args.iters)
    if args.time_limit is not None:
        opts = opts.replace(texture_time_limit_s=args.time_limit)
    if args.start == "balls":  # the start before the cloud hull: nothing outside the balls' support
        import cloudfit.fit.texture as texture_module

        texture_module.cloud_hull = lambda spec, cameras, clouds: torch.zeros(spec.shape, dtype=torch.bool)
    target = load_target(Path(args.photos) / args.only, max_size=opts.max_size, kind="photo")
    model, _, _ = build_model(target, opts)
    fm = {k: v for k, v in rep["info"]["final_model"].items() if v is not None}
    model.settings = dataclasses.replace(model.settings, **fm)
    H, W = target.image.shape[:2]
    rng = np.random.default_rng(0)
    b = args.block
    if b > 0:
        held_blocks = rng.random(((H + b - 1) // b, (W + b - 1) // b)) < 0.5
        held = np.kron(held_blocks, np.ones((b, b), bool))[:H, :W]
    else:
        held = np.zeros((H, W), bool)
    weight = np.where(held, 0.0, target.weight)
    data = build_levels(target.image, weight, target.cloud, 1, model.dtype, opts.loss_mask)[0]
    loss_fn = LossFunction(opts.loss, data, opts.log_eps)
    # the round's cloud-hull start reads the view's cloud mask: a held-out pixel must not tell it
    # whether it is cloud or sky, so held pixels count as cloud there (they veto no voxel). (The
    # rows of docs/data/photo_texture_start.csv with --block 4 --start hull were run before this
    # line: their start knew the held-out blocks' mask, which can only have helped those blocks.)
    data = dataclasses.replace(data, cloud=data.cloud | torch.as_tensor(held, device=data.cloud.device))
    with torch.no_grad():
        img0 = model.render(state.to(model.dtype), W, H)[0].double().numpy()
    tex = texture_round([(model, data, loss_fn)], state, opts)
    img1 = tex.images[0][0]
    cloud = target.cloud & (target.weight > 0)
    sky = ~target.cloud & (target.weight > 0)
    alpha1 = tex.images[0][1]
    row = dict(photo=args.only, block_px=b, start=args.start, texture_smooth=opts.texture_smooth,
               held_cloud_px=int((cloud & held).sum()),
               kept_cloud_px=int((cloud & ~held).sum()),
               iterations=tex.info["iterations"], stopped_by=tex.info["stopped_by"],
               held_metaballs=relative_rmse(img0, target.image, cloud & held),
               held_textured=relative_rmse(img1, target.image, cloud & held),
               kept_metaballs=relative_rmse(img0, target.image, cloud & ~held),
               kept_textured=relative_rmse(img1, target.image, cloud & ~held),
               sky_alpha_median=float(np.median(alpha1[sky])) if sky.any() else float("nan"),
               sky_alpha_mean=float(np.mean(alpha1[sky])) if sky.any() else float("nan"), time_s=tex.info["time_s"])
    print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
    if args.csv:
        out = Path(args.csv)
        out.parent.mkdir(parents=True, exist_ok=True)
        with out.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(row))
            w.writeheader()
            w.writerow(row)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
