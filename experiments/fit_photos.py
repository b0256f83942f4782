"""Fit the real photographs in /work/shared/photos (used by path, never copied into the repo).

For each JPEG: automatic cloud/sky/ignore mask, default photo camera (see docs/fitting.md), free
balls, g, albedo, sun direction, exposure and white balance, the photo's own sky as a fixed
background; the EXR panorama (a clear sky, no cloud) is run too, to show the no-cloud status.
Writes docs/img/fit_photo_<name>.png (target | fit | |difference| x 4 | loss weight, < 300 kB)
and docs/data/fit_photos.csv (masked relative RMSE on the cloud pixels, SSIM over the image and
over the cloud, g, albedo, exposure, balls, status, time). Where the voxel texture round ran
(``texture_iters``, on by default for photos) the image and metrics are the textured cloud's;
``metaball_cloud_rel_rmse`` is the metaball model's before it, ``texture`` the round's summary.

    OMP_NUM_THREADS=1 python experiments/fit_photos.py [--photos DIR] [--set key=value ...]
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

from cloudfit.fit import FitOptions, fit, load_target  # noqa: E402
from cloudfit.fit.report import side_by_side  # noqa: E402

DEFAULT_PHOTOS = ROOT.parent / "shared" / "photos"
FIELDS = ["photo", "size", "cloud_fraction", "status", "balls", "cloud_rel_rmse", "metaball_cloud_rel_rmse", "image_rel_rmse",
          "ssim", "cloud_ssim",
          "g", "g_sigma", "albedo", "optical_thickness", "optical_thickness_sigma", "exposure_stops", "sun_elevation_deg",
          "sun_azimuth_deg", "time_s", "passes", "texture", "message"]


def pass_summary(info: dict) -> str:
    """The full-size stage's passes (final_structure_rounds, detail_balls): 'balls:cloud RMSE' each,
    '*' on the one kept, '+d' after the fractal-detail round; empty with one pass."""
    rec = info.get("final_structure_rounds") or {}
    passes = rec.get("passes") or []
    best = rec.get("best", {}).get("pass_index")
    after = rec.get("detail", {}).get("after_pass")
    out = []
    for i, p in enumerate(passes):
        r = p.get("cloud_rel_rmse")
        out.append(f"{'+d ' if after is not None and i == after + 1 else ''}{p['balls']}:"
                   f"{'-' if r is None else f'{r:.4f}'}{'*' if i == best else ''}")
    return " ".join(out)


def texture_summary(info: dict) -> str:
    """The voxel texture round (texture_iters): 'iterations it, stopped by, seconds'; empty without it."""
    t = info.get("texture")
    if not t:
        return ""
    return f"{t['iterations']} it ({t['stopped_by']}) {t['time_s']:.0f} s"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--photos", default=str(DEFAULT_PHOTOS))
    ap.add_argument("--only", help="comma-separated file names")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--img-dir", default=str(ROOT / "docs" / "img"))
    ap.add_argument("--csv", default=str(ROOT / "docs" / "data" / "fit_photos.csv"))
    ap.add_argument("--keep", help="directory for each fit's full outputs")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    opts = FitOptions(time_limit_s=150.0).with_overrides(args.set)
    photos = sorted(p for p in Path(args.photos).iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".exr"))
    if args.only:
        names = set(args.only.split(","))
        photos = [p for p in photos if p.name in names]
    rows = []
    Path(args.csv).parent.mkdir(parents=True, exist_ok=True)
    Path(args.img_dir).mkdir(parents=True, exist_ok=True)
    for p in photos:
        t0 = time.perf_counter()
        target = load_target(p, max_size=opts.max_size, kind="photo")  # the EXR panorama too: a photo
        res = fit(target, opts, outdir=(Path(args.keep) / p.stem) if args.keep else None, progress=False)
        dt = time.perf_counter() - t0
        m, s = res.metrics, res.state
        row = dict(photo=p.name, size=f"{target.width}x{target.height}", cloud_fraction=target.cloud_fraction,
                   status=res.status.name, balls=res.num_balls, cloud_rel_rmse=m.get("cloud_rel_rmse"),
                   image_rel_rmse=m.get("image_rel_rmse"), ssim=m.get("ssim"), cloud_ssim=m.get("cloud_ssim"),
                   g=float(s.g) if s is not None else None, g_sigma=res.uncertainty.get("g", {}).get("sigma"),
                   albedo=float(s.albedo) if s is not None else None,
                   optical_thickness=res.uncertainty.get("optical_thickness", {}).get("value"),
                   optical_thickness_sigma=res.uncertainty.get("optical_thickness", {}).get("sigma"),
                   exposure_stops=float(s.exposure_stops) if s is not None else None,
                   sun_elevation_deg=float(s.sun_elevation_deg) if s is not None else None,
                   sun_azimuth_deg=float(s.sun_azimuth_deg) if s is not None else None, time_s=dt,
                   passes=pass_summary(res.info), texture=texture_summary(res.info), message=res.message,
                   metaball_cloud_rel_rmse=m.get("metaball", {}).get("cloud_rel_rmse", m.get("cloud_rel_rmse")))
        rows.append(row)
        if res.fit_image is not None:
            side_by_side(Path(args.img_dir) / f"fit_photo_{p.stem}.png", target.image, res.fit_image, target.weight)
        print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=FIELDS)
            w.writeheader()
            for r in rows:
                w.writerow({k: (f"{v:.5g}" if isinstance(v, float) else v) for k, v in r.items()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
