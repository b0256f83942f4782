"""Compare the model sky with a real HDR panorama (Blender's sunrise world, Greg Zaal / HDRI Haven, CC0).

    OMP_NUM_THREADS=1 python experiments/sky_vs_photo.py [--photo PATH] [--out docs/img]

* finds the sun in the photo from its brightest pixel (elevation, azimuth in our = Blender's
  equirectangular convention, see cloudfit.sky_export);
* renders the model sky for that sun (observer on the ground, albedo 0.1) with the default
  (Bruneton 2017 clear-sky) constants and with a hazier variant (3x the Mie aerosol);
* prints colour ratios in sky regions free of trees and pylons: horizon / zenith per channel, the
  sky around the sun (3-10 degrees from it, above the sun) / zenith, and each region's R/G, B/G;
* writes docs/img/sky_compare.png (photo, model, hazy model; each normalised by its own zenith
  luminance and tone-mapped with the same exposure and sRGB curve; sky and the first 20 degrees below
  the horizon) and docs/img/sky_profiles.png (vertical profiles through the sun and opposite it).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cloudfit.imageio import linear_to_srgb, read_exr  # noqa: E402
from cloudfit.sky_export import equirect_directions, sky_image  # noqa: E402
from forward.atmosphere import Atmosphere  # noqa: E402

DEFAULT_PHOTO = ROOT.parent / "shared" / "photos" / "blender_world_sunrise.exr"
LUMA = np.array([0.2126, 0.7152, 0.0722])


def find_sun(img: np.ndarray) -> tuple[float, float, tuple[int, int]]:
    h, w, _ = img.shape
    lum = img @ LUMA
    j, i = np.unravel_index(int(np.argmax(lum)), lum.shape)
    el = 90.0 - 180.0 * (j + 0.5) / h
    az = 180.0 - 360.0 * (i + 0.5) / w
    return el, (az + 180.0) % 360.0 - 180.0, (int(j), int(i))


def region_masks(h: int, w: int, sun_el: float, sun_az: float) -> dict[str, np.ndarray]:
    d = equirect_directions(w, h).numpy()
    el = np.degrees(np.arcsin(np.clip(d[..., 2], -1, 1)))
    az = np.degrees(np.arctan2(d[..., 1], d[..., 0]))
    s = np.array([math.cos(math.radians(sun_el)) * math.cos(math.radians(sun_az)),
                  math.cos(math.radians(sun_el)) * math.sin(math.radians(sun_az)), math.sin(math.radians(sun_el))])
    ang = np.degrees(np.arccos(np.clip(d @ s, -1, 1)))
    daz = np.abs((az - sun_az + 180.0) % 360.0 - 180.0)
    u = (np.arange(w) + 0.5) / w
    # columns free of trees / pylons above 5 degrees elevation in the photo (checked by eye on a
    # preview): u in [0.0, 0.11] (anti-sun side) and [0.19, 0.28] (side)
    clear = ((u <= 0.11) | ((u >= 0.19) & (u <= 0.28)))[None, :] & np.ones((h, 1), bool)
    return {
        "zenith": el >= 80.0,
        "horizon_antisun": (el >= 5.0) & (el <= 10.0) & clear & (daz >= 140.0),
        "horizon_side": (el >= 5.0) & (el <= 10.0) & clear & (daz >= 60.0) & (daz < 140.0),
        "around_sun": (ang >= 3.0) & (ang <= 10.0) & (el >= sun_el),
        "sun_ring_10_20": (ang >= 10.0) & (ang <= 20.0) & (el >= sun_el + 3.0),
        "mid_antisun_45": (np.abs(el - 45.0) <= 5.0) & (daz >= 150.0),
    }


def region_stats(img: np.ndarray, masks: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: img[m].mean(0) for k, m in masks.items()}


def describe(name: str, st: dict[str, np.ndarray]) -> dict[str, tuple]:
    z = st["zenith"]
    out = {}
    for k, v in st.items():
        ratio = v / z
        out[k] = (ratio, v[0] / v[1], v[2] / v[1], float(v @ LUMA / (z @ LUMA)))
    print(f"\n== {name}")
    # (R/Rz)/(B/Bz) does not depend on the photo's unknown white balance (per-channel gains cancel)
    print(f"{'region':18s} {'R/Rz':>7s} {'G/Gz':>7s} {'B/Bz':>7s} {'Y/Yz':>7s} {'(R/Rz)/(B/Bz)':>14s}"
          f" {'R/G':>6s} {'B/G':>6s}")
    for k, (ratio, rg, bg, y) in out.items():
        print(f"{k:18s} {ratio[0]:7.2f} {ratio[1]:7.2f} {ratio[2]:7.2f} {y:7.2f} {ratio[0] / ratio[2]:14.2f}"
              f" {rg:6.3f} {bg:6.3f}")
    return out


def tone(img: np.ndarray, zenith: np.ndarray, rows: slice) -> np.ndarray:
    x = img[rows] / float(zenith @ LUMA) * 0.18  # zenith luminance -> 0.18 (mid grey)
    x = x / (1.0 + (x @ LUMA)[..., None] / 4.0)  # gentle shoulder (same for every panel)
    return (linear_to_srgb(x) * 255.0 + 0.5).astype(np.uint8)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--photo", default=str(DEFAULT_PHOTO))
    ap.add_argument("--out", default=str(ROOT / "docs" / "img"))
    ap.add_argument("--width", type=int, default=512)
    args = ap.parse_args(argv)

    photo = read_exr(args.photo)["RGB"].astype(np.float64)
    H, W, _ = photo.shape
    sun_el, sun_az, (sj, si) = find_sun(photo)
    print(f"photo {W}x{H}; brightest pixel row {sj} col {si} -> sun elevation {sun_el:.2f} deg, "
          f"azimuth {sun_az:.2f} deg")

    models = {
        "model (clear, Bruneton 2017 constants)": Atmosphere(),
        "model (hazy: 3x Mie aerosol)": Atmosphere(mie_extinction_km=3 * 4.44e-3),
    }
    imgs = {"photo": photo}
    for name, atm in models.items():
        img = sky_image(sun_el, sun_az, W, H, altitude_km=0.0, ground_albedo=0.1, atmosphere=atm)
        imgs[name] = img.astype(np.float64)

    masks = region_masks(H, W, sun_el, sun_az)
    for k, m in masks.items():
        print(f"region {k}: {int(m.sum())} pixels")
    results = {name: describe(name, region_stats(img, masks)) for name, img in imgs.items()}

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from PIL import Image

    # side by side (stacked): rows from the zenith to 20 degrees below the horizon, downsampled
    step = max(1, W // args.width)
    panels = []
    for img in imgs.values():
        small = img[::step, ::step]
        z = small[masks["zenith"][::step, ::step]].mean(0)
        panels.append(tone(small, z, slice(0, int(small.shape[0] * (110.0 / 180.0)))))
        panels.append(np.full((3, panels[-1].shape[1], 3), 255, np.uint8))
    strip = np.concatenate(panels[:-1], 0)
    pil = Image.fromarray(strip).quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    pil.save(out / "sky_compare.png", optimize=True)
    print(f"wrote {out / 'sky_compare.png'} ({(out / 'sky_compare.png').stat().st_size // 1024} kB): top to bottom "
          + ", ".join(imgs))

    # vertical profiles through the sun's azimuth and the opposite one
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    el_rows = 90.0 - 180.0 * (np.arange(H) + 0.5) / H
    col_sun = si
    col_anti = int(((si + W / 2) % W))
    sel = (el_rows >= 1.0)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    styles = {"photo": "k-", list(models)[0]: "b-", list(models)[1]: "r--"}
    for name, img in imgs.items():
        zen = img[masks["zenith"]].mean(0)
        for col, lab, ls in ((col_sun, "sun azimuth", styles[name]), (col_anti, "anti-sun", styles[name])):
            band = img[:, max(0, col - 4):col + 5].mean(1)
            y = band @ LUMA / (zen @ LUMA)
            ax = 0 if lab == "sun azimuth" else 1
            axes[ax].semilogy(el_rows[sel], y[sel], ls, label=name if ax == 0 else None)
            if ax == 1:
                axes[2].plot(el_rows[sel], (band[:, 2] / band[:, 0])[sel], ls, label=name)
    axes[0].set_title("luminance / zenith, through the sun")
    axes[1].set_title("luminance / zenith, opposite the sun")
    axes[2].set_title("B/R, opposite the sun")
    for a in axes:
        a.set_xlabel("elevation (deg)")
        a.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "sky_profiles.png", dpi=80)
    print(f"wrote {out / 'sky_profiles.png'} ({(out / 'sky_profiles.png').stat().st_size // 1024} kB)")
    _ = results
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
