"""The fitting acceptance set: ten random clouds with real-cloud optics rendered by Mitsuba 3
volpath (through cloudfit/mitsuba_export.py, Russian roulette off), i.e. by a renderer the fit's
model is not. Used by experiments/fit_acceptance.py.

Per target (seed 0..9), in out/acceptance/<name>/ (another image size: out/acceptance<size>/<name>/):
    target.exr   mean of the two halves; alpha = 1 - exp(-tau) of the true density along the camera
                 rays (geometry only: the cloud mask, not the transport)
    halves.npz   the two independent Mitsuba halves (for the target's own noise floor)
    scene.toml   the scene (camera, sun, sky, medium, true metaballs)
    truth.json   g, albedo, phase, optical thickness along the view, sun geometry, sky, spp, time

Optics drawn as for water clouds in visible light: optical thickness along the view (median over
the pixels with alpha > 0.5) log-uniform in 10-80 (set through the extinction scale), single-
scattering albedo 1 - 10^U(-5, -2), g uniform in 0.75-0.9, Henyey-Greenstein for even seeds and
Cornette-Shanks for odd; the sun 20-45 deg high in front of the cloud (behind the camera), at the
side, or behind the cloud (cycling with the seed); dim and bright constant skies alternating.

    python experiments/acceptance_targets.py [spp_per_half] [size] [n] [threads]

Cost (measured, Mitsuba 3.9.1 llvm_ad_rgb on this project's x86-64 CPU): about 2 ms of one core per
sample at albedo 0.9999 and optical thickness 25 (Russian roulette off, so every path random-walks
until it leaves the cloud: hundreds to thousands of real and null collisions); hence small images and
few samples, compared on 4x4-pixel blocks with the noise of the two halves subtracted.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cloudfit.fit.targets import random_cloud_scene  # noqa: E402
from cloudfit.imageio import write_exr  # noqa: E402
from cloudfit.mitsuba_export import mitsuba_module, render_mitsuba  # noqa: E402
from cloudfit.scene import build_scene, parse_scene  # noqa: E402
from forward.render import RenderSettings, render  # noqa: E402

OUT = ROOT / "out" / "acceptance"
GEOMETRIES = ("front", "side", "behind")
SKIES = {"dim": [0.01, 0.015, 0.03], "bright": [0.06, 0.09, 0.16]}


def view_optical_depth(scene_dict: dict, view: int = 0) -> tuple[np.ndarray, float]:
    """(tau per pixel along the camera rays, median over alpha > 0.5) of a scene's density, seen
    by its camera (``view``: the i-th ``[[camera]]`` of a scene with several)."""
    st = build_scene(parse_scene(scene_dict).view(view), dtype=torch.float64)
    with torch.no_grad():
        res = render(st.density, st.medium, st.sun, st.sky, st.camera, RenderSettings(first_order="midpoint"),
                     st.ray_hull())
    tau = -np.log(np.clip(res.transmittance.double().numpy(), 1e-300, 1.0))
    sel = tau > np.log(2.0)
    return tau, float(np.median(tau[sel])) if sel.any() else 0.0


def set_folder(size: int) -> Path:
    """out/acceptance for the 64^2 set, out/acceptance<size> for another size."""
    return OUT if size == 64 else OUT.with_name(f"acceptance{size}")


def acceptance_scene(seed: int, size: int = 64, resolution: int = 40) -> tuple[dict, dict]:
    rng = np.random.default_rng(10_000 + seed)
    sd = random_cloud_scene(seed, size=size, resolution=resolution)
    geometry = GEOMETRIES[seed % 3]
    sky = "dim" if seed % 2 == 0 else "bright"
    az = {"front": 270.0, "side": 0.0 if rng.random() < 0.5 else 180.0, "behind": 90.0}[geometry] + rng.uniform(-25, 25)
    g = float(rng.uniform(0.75, 0.9))
    one_minus_albedo = float(10 ** rng.uniform(-5, -2))
    phase = "henyey_greenstein" if seed % 2 == 0 else "cornette_shanks"
    tau_target = float(np.exp(rng.uniform(np.log(10.0), np.log(80.0))))
    sd["medium"].update(g=g, albedo=1.0 - one_minus_albedo, phase=phase, rayleigh_fraction=0.0)
    sd["sun"].update(elevation_deg=float(rng.uniform(20.0, 45.0)), azimuth_deg=float(az % 360.0))
    sd["sky"]["radiance"] = SKIES[sky]
    _, tau0 = view_optical_depth(sd)
    sd["medium"]["extinction_scale"] = float(sd["medium"]["extinction_scale"] * tau_target / tau0)
    tau, tau_med = view_optical_depth(sd)
    truth = dict(seed=seed, g=g, albedo=1.0 - one_minus_albedo, one_minus_albedo=one_minus_albedo, phase=phase,
                 optical_thickness=tau_med, extinction_scale=sd["medium"]["extinction_scale"],
                 geometry=geometry, sun=sd["sun"], sky=sky, sky_radiance=SKIES[sky],
                 n_balls=len(sd["density"]["metaballs"]))
    return sd, truth


def make_target(seed: int, spp: int, size: int) -> Path:
    import tomli_w

    sd, truth = acceptance_scene(seed, size)
    d = set_folder(size) / f"seed{seed}"
    if (d / "truth.json").is_file():
        return d
    d.mkdir(parents=True, exist_ok=True)
    st = build_scene(parse_scene(sd))
    t0 = time.perf_counter()
    halves = [render_mitsuba(st.density, st.medium, st.sun, st.sky, st.camera, spp=spp, seed=7000 + 2 * seed + k)
              for k in range(2)]
    seconds = time.perf_counter() - t0
    tau, _ = view_optical_depth(sd)
    img = 0.5 * (halves[0] + halves[1])
    np.savez(d / "halves.npz", a=halves[0], b=halves[1])
    write_exr(d / "target.exr", img, 1.0 - np.exp(-tau))
    (d / "scene.toml").write_text(tomli_w.dumps(sd), encoding="utf-8")
    mi = mitsuba_module()
    truth.update(spp=2 * spp, mitsuba_variant=mi.variant(), mitsuba_seconds=seconds)
    (d / "truth.json").write_text(json.dumps(truth, indent=1), encoding="utf-8")
    print(f"seed{seed}: tau {truth['optical_thickness']:.1f} g {truth['g']:.3f} 1-a {truth['one_minus_albedo']:.1e} "
          f"{truth['phase']} {truth['geometry']} {truth['sky']} sky, {seconds:.0f} s", flush=True)
    return d


def main() -> None:
    spp = int(sys.argv[1]) if len(sys.argv) > 1 else 16
    size = int(sys.argv[2]) if len(sys.argv) > 2 else 64
    n = int(sys.argv[3]) if len(sys.argv) > 3 else 10
    threads = int(sys.argv[4]) if len(sys.argv) > 4 else 1
    torch.set_num_threads(1)
    import drjit as dr

    mitsuba_module()
    dr.set_thread_count(threads)
    for seed in range(n):
        make_target(seed, spp, size)


if __name__ == "__main__":
    main()
