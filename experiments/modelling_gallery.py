"""Pictures and timing for docs/modelling.md: fractal metaball clouds (paper section 4).

Renders each cloud with the exact analytic optical depth of the metaball field
(``forward.metaballs.metaball_optical_depth``) through the pinhole camera that ``cloudfit model``
writes into its scene, shown as alpha = 1 - exp(-extinction_scale * tau) over a sky colour, and times
``grow_cloud`` for a 350-ball cloud (median of 5).

    OMP_NUM_THREADS=1 python experiments/modelling_gallery.py          # writes docs/img/modelling_*.png
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from cloudfit.model_cli import FOV_DEG, frame_camera  # noqa: E402
from cloudfit.modelling import CLOUD_TYPES, Metaballs, grow_cloud, grow_levels  # noqa: E402
from forward.camera import PinholeCamera  # noqa: E402
from forward.metaballs import metaball_optical_depth  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
EXTINCTION = 40.0  # km^-1 per unit density, as in the scene TOML
SKY = np.array([0.45, 0.62, 0.85])
CLOUD = np.array([1.0, 1.0, 1.0])


def render_alpha(balls: Metaballs, frame: Metaballs | None = None, size: int = 160, extinction: float = EXTINCTION,
                 chunk: int = 4096) -> np.ndarray:
    """1 - exp(-extinction * tau) per pixel, tau the exact metaball optical depth (km x density)."""
    position, look_at = frame_camera(frame or balls)
    t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    cam = PinholeCamera(t(position), t(look_at), t([0.0, 0.0, 1.0]), FOV_DEG, size, size)
    o, d = cam.generate_rays()
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    c, r, s = balls.to_torch(torch.float64)
    out = []
    with torch.no_grad():
        for i in range(0, o.shape[0], chunk):
            out.append(metaball_optical_depth(o[i:i + chunk], d[i:i + chunk], c, r, s))
    tau = torch.cat(out).reshape(size, size).numpy()
    return 1.0 - np.exp(-extinction * tau)


def composite(alpha: np.ndarray) -> np.ndarray:
    return (1.0 - alpha[..., None]) * SKY + alpha[..., None] * CLOUD


def save_panels(path: Path, panels: list[tuple[str, np.ndarray]], suptitle: str) -> None:
    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(2.6 * n, 2.9), dpi=90)
    axes = np.atleast_1d(axes)
    for ax, (title, img) in zip(axes, panels, strict=True):
        ax.imshow(np.clip(img, 0, 1), interpolation="nearest")
        ax.set_title(title, fontsize=8)
        ax.axis("off")
    fig.suptitle(suptitle, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    print(f"wrote {path.relative_to(ROOT)} ({path.stat().st_size / 1024:.0f} kB)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--size", type=int, default=160, help="pixels per panel side")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)

    # growth level by level (cumulus), all panels framed like the final cloud
    levels = grow_levels("cumulus", seed=args.seed)
    final = levels[-1]
    panels = [(f"level {i}: {len(b)} balls", composite(render_alpha(b, final, args.size))) for i, b in enumerate(levels)]
    save_panels(args.out / "modelling_growth.png", panels,
                f"cumulus, seed {args.seed}: base balls, then 3 growth levels (alpha = 1 - exp(-40 tau))")

    # one picture per cloud type (front view and view from below-side)
    for name in CLOUD_TYPES:
        lv = grow_levels(name, seed=args.seed)
        balls = lv[-1]
        lo, hi = balls.bounds()
        img = composite(render_alpha(balls, size=args.size))
        base = composite(render_alpha(lv[0], balls, args.size))
        size_txt = f"{hi[0] - lo[0]:.1f} x {hi[1] - lo[1]:.1f} x {hi[2] - lo[2]:.1f} km"
        save_panels(args.out / f"modelling_{name}.png",
                    [(f"base: {CLOUD_TYPES[name].n_base} balls", base), (f"grown: {len(balls)} balls", img)],
                    f"{name} (seed {args.seed}), support {size_txt}")

    # the flat-bottom parameter
    panels = []
    for fb in (0.0, 0.5, 1.0):
        b = grow_cloud("cumulus", seed=args.seed, flat_bottom=fb)
        below = float(np.mean(b.centres[CLOUD_TYPES["cumulus"].n_base:, 2] < 1.0))
        panels.append((f"flat_bottom {fb}: {100 * below:.0f}% below base", composite(render_alpha(b, size=args.size))))
    save_panels(args.out / "modelling_flat_bottom.png", panels,
                f"cumulus seed {args.seed}: share of spawned balls centred below the base (z = 1 km)")

    # timing: 350-ball clouds, median of 5 (after one warm-up)
    for name in CLOUD_TYPES:
        grow_cloud(name, seed=0, n_balls=350)
        times = []
        for k in range(5):
            t0 = time.perf_counter()
            grow_cloud(name, seed=k, n_balls=350)
            times.append(time.perf_counter() - t0)
        print(f"grow_cloud({name!r}, n_balls=350): median {statistics.median(times):.3f} s "
              f"(min {min(times):.3f}, max {max(times):.3f}) over 5 seeds, torch threads {torch.get_num_threads()}")


if __name__ == "__main__":
    main()
