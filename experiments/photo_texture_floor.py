"""Where a photo fit's cloud RMSE comes from: texture finer than the fit can draw, or shading.

For each photo (loaded as a fit loads it: ``load_target(path, max_size=...)``), over the pixels the fit
scores as cloud (``cloud & weight > 0``), relative RMSE as the fit reports it (``relative_rmse``):

* ``blur_S``: the photo against itself blurred by a Gaussian of S pixels (per channel). A fit that
  renders the photo perfectly but only down to that scale scores this; it is a floor for any model
  whose image carries no detail finer than S.
* with ``--fits DIR`` (a ``fit_photos.py --keep DIR`` output, ``DIR/<stem>/fit.exr``): the fit's own
  RMSE, split into its residual's low-pass part (Gaussian of ``--split`` px) and the rest (high-pass);
  the two add in quadrature to the total.

    python experiments/photo_texture_floor.py [--fits out/photos128d/keep] [--csv docs/data/photo_texture_floor.csv]
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cloudfit.fit import load_target  # noqa: E402
from cloudfit.fit.losses import relative_rmse  # noqa: E402
from cloudfit.imageio import read_exr  # noqa: E402

PHOTOS = ["ccsn_Cu-N017.jpg", "ccsn_Cu-N031.jpg", "ccsn_Cu-N083.jpg", "ccsn_Cu-N091.jpg",
          "kde_Kite_by_Risto_Saukonpaa_2560x1600.jpg"]
BLURS = (0.7, 1.5, 3.0)


def blur(img: np.ndarray, sigma_px: float) -> np.ndarray:
    """Per-channel Gaussian blur of an (H, W, 3) image (edges reflected)."""
    return np.stack([gaussian_filter(img[..., c], sigma_px) for c in range(img.shape[-1])], -1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--photos", default=str(ROOT.parent / "shared" / "photos"))
    ap.add_argument("--max-size", type=int, default=128)
    ap.add_argument("--fits", help="fit_photos.py --keep directory with <stem>/fit.exr")
    ap.add_argument("--split", type=float, default=3.0, help="Gaussian (px) separating the residual's low and high pass")
    ap.add_argument("--csv", default=str(ROOT / "docs" / "data" / "photo_texture_floor.csv"))
    args = ap.parse_args(argv)
    rows = []
    for name in PHOTOS:
        t = load_target(Path(args.photos) / name, max_size=args.max_size)
        img, m = t.image, t.cloud & (t.weight > 0)
        row: dict = dict(photo=name, size=f"{img.shape[1]}x{img.shape[0]}", cloud_px=int(m.sum()))
        for s in BLURS:
            row[f"blur_{s}"] = round(relative_rmse(blur(img, s), img, m), 4)
        fit_path = Path(args.fits) / Path(name).stem / "fit.exr" if args.fits else None
        if fit_path is not None and fit_path.is_file():
            fit = read_exr(fit_path)["RGB"].astype(np.float64)
            res = fit - img
            low = blur(res, args.split)
            scale = float(np.sqrt(np.mean(img[m] ** 2)))
            row.update(fit=round(relative_rmse(fit, img, m), 4),
                       fit_low=round(float(np.sqrt(np.mean(low[m] ** 2))) / scale, 4),
                       fit_high=round(float(np.sqrt(np.mean((res - low)[m] ** 2))) / scale, 4))
        rows.append(row)
        print(" ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    fields = list(dict.fromkeys(k for r in rows for k in r))
    out = Path(args.csv)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    tmp.replace(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
