"""A sharper metaball edge for photo fits, tried and measured (not part of the model).

Runs ``fit_photos.py`` with the fit's voxelised metaball field passed through a soft threshold:
``rho = F s((F - t) / (w t) + 1/2)``, ``s`` the C1 smoothstep, ``t = RATIO x`` the mean ball centre
density, ``w = WIDTH`` (0.5): the kernel's soft outer shell (as wide as the ball) becomes a band
``w t / |grad F|`` thick. RATIO 0 is the plain field. Everything else is ``fit_photos.py``'s (its
arguments pass through).

    SHARP_RATIO=0.3 OMP_NUM_THREADS=1 python experiments/photo_edge_threshold.py --only ccsn_Cu-N031.jpg \\
        --set time_limit_s=1200 --set detail_balls=48 --csv out/edge.csv --img-dir out/edge_img

Measured 2026-12-24 (docs/fitting.md, "Photos"): on N031 the threshold made the fit worse at both
grid resolutions tried (64 voxels: 15.2 % plain, 15.3 % at 0.15, 15.9 % at 0.3; 96 voxels: 14.5 %
plain, 16.1 % at 0.3), so it is not in the model.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

import cloudfit.fit.params as fit_params  # noqa: E402

RATIO = float(os.environ.get("SHARP_RATIO", "0.3"))
WIDTH = float(os.environ.get("SHARP_WIDTH", "0.5"))
_voxelize = fit_params.voxelize_metaballs


def sharpened(centres, radii, densities, spec, *args, **kwargs):
    """The fit's voxeliser, its field faded to 0 below RATIO x the mean centre density."""
    field = _voxelize(centres, radii, densities, spec, *args, **kwargs)
    if RATIO <= 0:
        return field
    t = RATIO * densities.mean()
    u = torch.clamp((field - t) / (WIDTH * t) + 0.5, 0.0, 1.0)
    return field * u * u * (3.0 - 2.0 * u)


fit_params.voxelize_metaballs = sharpened  # type: ignore[assignment]

import fit_photos  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(fit_photos.main(sys.argv[1:]))
