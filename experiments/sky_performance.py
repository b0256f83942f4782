"""Timings of the sky model and of the eq. 7 sky-light machinery, and (``--spectral``) the spectral
sampling study that chose ``forward.atmosphere.DEFAULT_NUM_WAVELENGTHS``.

    OMP_NUM_THREADS=1 python experiments/sky_performance.py [--spectral] [--repeat 3]

Printed numbers (docs/sky.md quotes them):
* one-time atmosphere tables (sun-independent: transmittance, multiple scattering, ground irradiance);
* ``AtmosphereSky`` precompute for one sun position (the per-sun cost), and its lookups;
* ``element_transmittances`` for K = 6, 14, 26 (+ the sun) at 128^3 voxels;
* ``element_intensities`` per view direction.
Spectral study: the sun and sky at sunset and in twilight with N = 4 ... 64 wavelengths for each
spectral scheme against a 400-band (1 nm) reference: max per-channel error relative to luminance and
the CIE xy chromaticity error.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from forward import colour  # noqa: E402
from forward.atmosphere import Atmosphere, AtmosphereSky  # noqa: E402
from forward.grid import GridSpec  # noqa: E402
from forward.lights import direction_from_angles  # noqa: E402
from forward.sky_light import element_intensities, element_transmittances, sky_elements  # noqa: E402


def timed(fn, repeat: int) -> tuple[float, float]:
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return min(ts), statistics.median(ts)


def performance(repeat: int) -> None:
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), float32")

    def tables():
        a = Atmosphere()
        a.precompute()

    a = Atmosphere()
    t0 = time.perf_counter()
    a._transmittance_lut(torch.float32, None)
    t1 = time.perf_counter()
    a._ms_lut(torch.float32, None)
    t2 = time.perf_counter()
    a._irradiance_lut(torch.float32, None)
    t3 = time.perf_counter()
    print(f"atmosphere tables (once per atmosphere, sun-independent): transmittance {t1 - t0:.3f} s, "
          f"multiple scattering {t2 - t1:.3f} s, ground irradiance {t3 - t2:.3f} s")
    mn, md = timed(tables, repeat)
    print(f"  all tables: min {mn:.3f} s, median {md:.3f} s")

    for el in (60.0, 7.9, -4.0):
        sun = direction_from_angles(el, 30.0)
        mn, md = timed(lambda sun=sun: AtmosphereSky(sun, altitude_km=1.0, atmosphere=a), repeat)
        print(f"AtmosphereSky precompute, sun {el:5.1f} deg, LUT 64x64: min {mn:.3f} s, median {md:.3f} s")
    sky = AtmosphereSky(direction_from_angles(7.9, 30.0), altitude_km=1.0, atmosphere=a)
    d = torch.randn(512 * 1024, 3)
    d = d / d.norm(dim=-1, keepdim=True)
    mn, md = timed(lambda: sky.radiance(d), repeat)
    print(f"AtmosphereSky.radiance, 512x1024 directions: min {mn:.3f} s")
    d4 = d[:4096]
    mn, md = timed(lambda: a.sky_radiance(d4, direction_from_angles(7.9, 30.0), 1.0), repeat)
    print(f"Atmosphere.sky_radiance (direct ray march), 4096 directions: min {mn:.3f} s")

    spec = GridSpec((0.0, 0.0, 0.0), (2.56, 2.56, 2.56), (128, 128, 128))
    ext = torch.rand(128, 128, 128, generator=torch.Generator().manual_seed(0)) * 20.0
    for K, sun in ((6, None), (14, None), (26, None), (26, direction_from_angles(20.0, 30.0))):
        el = sky_elements(K, sun_direction=sun)
        mn, md = timed(lambda el=el: element_transmittances(ext, spec, el), repeat)
        tag = f"K={K}" + (" + sun" if sun is not None else "")
        print(f"element_transmittances {tag:10s} at 128^3: min {mn:.3f} s, median {md:.3f} s")

    el = sky_elements(26, sun_direction=sky.sun_direction)
    views = d[:256]
    mn, md = timed(lambda: element_intensities(views, sky, el, g=0.85), repeat)
    print(f"element_intensities (K=27, defaults), 256 views: min {mn:.3f} s = {mn / 256 * 1e3:.2f} ms/view")


def spectral_study() -> None:
    torch.set_default_dtype(torch.float64)

    def measure(N: int, scheme: str) -> dict:
        a = Atmosphere(num_wavelengths=N, spectral_scheme=scheme)
        out = {}
        for el in (10.0, 2.0, 0.5):
            out[f"sun {el:g}"] = a.sun_irradiance_at(1.0, direction_from_angles(el, 0.0))
        d = torch.stack([direction_from_angles(90.0, 0.0), direction_from_angles(3.0, 0.0),
                         direction_from_angles(3.0, 180.0), direction_from_angles(20.0, 90.0)])
        for el in (2.0, -4.0):
            r = a.sky_radiance(d, direction_from_angles(el, 0.0), 1.0)
            for i, n in enumerate(("zenith", "horizon sun", "horizon anti", "side 20")):
                out[f"sky {el:g}: {n}"] = r[i]
        return out

    t = time.perf_counter()
    ref = measure(400, "band")
    print(f"reference: 400 bands of 1 nm ({time.perf_counter() - t:.0f} s)")
    for k, v in ref.items():
        print(f"  {k:22s} RGB {v[0]:.5f} {v[1]:.5f} {v[2]:.5f}")
    print(f"\n{'scheme':9s} {'N':>3s}  {'max err':>8s} {'(sun 0.5 excl.)':>15s} {'max dxy':>8s}  worst")
    for scheme in ("centroid", "band", "linear"):
        for N in (4, 8, 12, 16, 24, 32, 64):
            res = measure(N, scheme)
            err = {k: float((res[k] - ref[k]).abs().max() / colour.luminance(ref[k])) for k in ref}
            dxy = {k: float((colour.chromaticity_xy(res[k]) - colour.chromaticity_xy(ref[k])).norm()) for k in ref}
            worst = max(err, key=err.get)
            rest = max(v for k, v in err.items() if k != "sun 0.5")
            print(f"{scheme:9s} {N:3d}  {100 * err[worst]:7.2f}% {100 * rest:14.2f}% {max(dxy.values()):8.4f}  {worst}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spectral", action="store_true", help="run the spectral sampling study (about a minute)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    performance(args.repeat)
    if args.spectral:
        print()
        spectral_study()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
