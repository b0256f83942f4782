"""g free, several views: can the fit recover the asymmetry parameter when the image set shows the
cloud from the sun's side, from the side and looking towards the sun (the silver lining), on targets
rendered by Mitsuba 3 volpath (not by the fit's model)?

Per cloud (seed), in out/multiview_g/seed<k>/:
    view<i>.exr   Mitsuba volpath, mean of two independent halves (halves<i>.npz); alpha =
                  1 - exp(-tau) of the true density along the camera rays (the cloud mask only)
    scene.toml    the scene with its three [[camera]] tables and the true metaballs
    truth.json    optics, optical thickness along each view, spp, Mitsuba time
    fit/          the fit of the three views (report.json, fitted_scene.toml, ...)

Clouds and optics as in the single-view acceptance set (experiments/acceptance_targets.py, same
seeds): ``random_cloud_scene``, optical thickness along view 0 log-uniform in 10-80, albedo
1 - 10^U(-5, -2), g uniform in 0.75-0.9, Henyey-Greenstein for even seeds and Cornette-Shanks for
odd, sun 20-45 deg high, dim and bright constant skies alternating. Views: three cameras 6 km from
the cloud, 1.2 km high: view 0 with the sun behind the camera (front-lit), view 1 at 90 deg to it
(side-lit), view 2 looking towards the sun (backlit: the scattering angle of the sunlight that
reaches the camera is about the sun's elevation, where the phase function's forward peak shows).

The fit: the default options with g free: the g prior made flat (``prior_g = [0.85, 10]``), g
started at 0.6 (outside the truth's band, so the images have to move it), ``hold_g_below_information
= 0`` (never held); every other prior (albedo, sun above the horizon) as by default. Per target:
g with its sigma and |g error|, optical thickness along view 0, log10(1 - albedo), each view's cloud
relative RMSE on 4x4 blocks against the target's own noise floor (two Mitsuba halves), time.

    python experiments/fit_multiview_g.py render [seeds] [size] [spp_per_half]
    python experiments/fit_multiview_g.py fit [seeds] [key=value ...]   # FitOptions overrides, e.g. time_limit_s=600;
                                                   # sub=NAME: a variant's folder (default fit)
    python experiments/fit_multiview_g.py truth [seeds] [NAME] [ns]  # the truth's and the fit's image loss under
                                                   # ordinates n in ns (default 2,6) -> NAME/truth_loss.json
    python experiments/fit_multiview_g.py montage [seeds] [NAME]  # -> docs/img/multiview_g_seed<k>.png
    python experiments/fit_multiview_g.py table [NAME]  # -> docs/data/fit_multiview_g.csv (_NAME.csv)

One torch thread and one Dr.Jit thread per process (run two processes for two cores).
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from acceptance_targets import SKIES, view_optical_depth  # noqa: E402
from fit_acceptance import blocks  # noqa: E402

from cloudfit.fit.targets import random_cloud_scene  # noqa: E402
from cloudfit.fsutil import atomic_path, write_atomic  # noqa: E402

OUT = ROOT / "out" / "multiview_g"
VIEW_NAMES = ("front", "side", "towards_sun")
G_FREE = dict(prior_g=[0.85, 10.0], g_init=0.6, hold_g_below_information=0.0)


def scene_for(seed: int, size: int) -> tuple[dict, dict]:
    """The scene (three cameras around the cloud, relative to the sun) and its truth."""
    rng = np.random.default_rng(20_000 + seed)
    sd = random_cloud_scene(seed, size=size, resolution=40)
    sky = "dim" if seed % 2 == 0 else "bright"
    g = float(rng.uniform(0.75, 0.9))
    one_minus_albedo = float(10 ** rng.uniform(-5, -2))
    phase = "henyey_greenstein" if seed % 2 == 0 else "cornette_shanks"
    tau_target = float(np.exp(rng.uniform(np.log(10.0), np.log(80.0))))
    sun_az = float(rng.uniform(0.0, 360.0))
    sd["medium"].update(g=g, albedo=1.0 - one_minus_albedo, phase=phase, rayleigh_fraction=0.0)
    sd["sun"].update(elevation_deg=float(rng.uniform(20.0, 45.0)), azimuth_deg=sun_az)
    sd["sky"]["radiance"] = SKIES[sky]
    look = [0.0, 0.0, 1.55]
    cams = []
    for off in (0.0, 90.0, 180.0):  # camera azimuth seen from the cloud: on the sun's side, side, opposite
        a = math.radians(sun_az + off)
        cams.append(dict(position=[6.0 * math.cos(a), 6.0 * math.sin(a), 1.2], look_at=look, up=[0.0, 0.0, 1.0],
                         fov_deg=30.0, width=int(size), height=int(size)))
    sd["camera"] = cams
    _, tau0 = view_optical_depth(sd, 0)
    sd["medium"]["extinction_scale"] = float(sd["medium"]["extinction_scale"] * tau_target / tau0)
    taus = [view_optical_depth(sd, v)[1] for v in range(3)]
    truth = dict(seed=seed, g=g, albedo=1.0 - one_minus_albedo, one_minus_albedo=one_minus_albedo, phase=phase,
                 optical_thickness_views=taus, extinction_scale=sd["medium"]["extinction_scale"], sun=sd["sun"],
                 sky=sky, sky_radiance=SKIES[sky], n_balls=len(sd["density"]["metaballs"]))
    return sd, truth


def render_cloud(seed: int, size: int, spp: int) -> Path:
    import tomli_w

    from cloudfit.imageio import write_exr
    from cloudfit.mitsuba_export import mitsuba_module, render_mitsuba
    from cloudfit.scene import build_scene, parse_scene

    d = OUT / f"seed{seed}"
    if (d / "truth.json").is_file():
        return d
    d.mkdir(parents=True, exist_ok=True)
    sd, truth = scene_for(seed, size)
    write_atomic(d / "scene.toml", tomli_w.dumps(sd), fsync=False)
    cfg = parse_scene(sd)
    seconds = []
    for v in range(cfg.num_views):
        if (d / f"view{v}.exr").is_file():
            seconds.append(float("nan"))
            continue
        st = build_scene(cfg.view(v))
        t0 = time.perf_counter()
        halves = [render_mitsuba(st.density, st.medium, st.sun, st.sky, st.camera, spp=spp,
                                 seed=50_000 + 100 * seed + 2 * v + k) for k in range(2)]
        seconds.append(time.perf_counter() - t0)
        tau, _ = view_optical_depth(sd, v)
        with atomic_path(d / f"halves{v}.npz") as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, a=halves[0], b=halves[1])
        write_exr(d / f"view{v}.exr", 0.5 * (halves[0] + halves[1]), 1.0 - np.exp(-tau))
        print(f"seed{seed} view{v} ({VIEW_NAMES[v]}): {seconds[-1]:.0f} s", flush=True)
    truth.update(spp=2 * spp, size=size, mitsuba_variant=mitsuba_module().variant(), mitsuba_seconds=seconds)
    write_atomic(d / "truth.json", json.dumps(truth, indent=1), fsync=False)  # the seed's done-marker
    print(f"seed{seed}: tau {truth['optical_thickness_views'][0]:.1f} g {truth['g']:.3f} "
          f"1-a {truth['one_minus_albedo']:.1e} {truth['phase']} {truth['sky']} sky", flush=True)
    return d


def view_scores(d: Path, v: int, fit_img: np.ndarray) -> dict:
    """Cloud relative RMSE of the fit on 4x4 blocks against the target's own noise floor there."""
    from cloudfit.imageio import read_exr

    t = read_exr(d / f"view{v}.exr")
    img, alpha = t["RGB"].astype(np.float64), t["A"].astype(np.float64)
    h = np.load(d / f"halves{v}.npz")
    cb = blocks(alpha[..., None] > 0.5)[..., 0] > 0.99
    tb, fb, nb = blocks(img)[cb], blocks(fit_img)[cb], blocks(0.5 * (h["a"] - h["b"]))[cb]
    ref = math.sqrt(float(np.mean(tb ** 2)))
    rmse = math.sqrt(float(np.mean((fb - tb) ** 2))) / ref
    floor = math.sqrt(float(np.mean(nb ** 2))) / ref
    return dict(rmse_4x4=rmse, floor_4x4=floor, bias=float(np.mean(fb - tb) / np.mean(tb)))


def fit_cloud(seed: int, overrides: dict, sub: str = "fit") -> dict:
    """Fit the three views (resumable; a finished fit is only scored again) and score it."""
    from cloudfit.fit import FitOptions, fit
    from cloudfit.fit.views import load_views
    from cloudfit.imageio import read_exr
    from cloudfit.scene import load_scene

    d = OUT / f"seed{seed}"
    cfg = load_scene(d / "scene.toml")
    out = d / sub
    if not (out / "report.json").is_file() or (out / "checkpoint.pt").is_file():
        views = load_views([d / f"view{i}.exr" for i in range(cfg.num_views)], scene=cfg)
        fit(views, FitOptions(**{**G_FREE, **overrides}), outdir=out, resume=True, progress=False)
    rep = json.loads((out / "report.json").read_text())
    truth = json.loads((d / "truth.json").read_text())
    par, phys = rep["parameters"], rep["physical"]
    nan = float("nan")
    g, tau = par.get("g", {}), par.get("optical_thickness", {})
    row = dict(seed=seed, variant=sub, phase=truth["phase"], sky=truth["sky"],
               sun_elevation=truth["sun"]["elevation_deg"], spp=truth["spp"], status=rep["status"],
               balls=rep["balls"], true_balls=truth["n_balls"],
               g_true=truth["g"], g_fit=phys["g"], g_sigma=g.get("sigma", nan), g_error=phys["g"] - truth["g"],
               g_sigma_laplace=g.get("sigma_laplace", nan), g_sigma_image_only=g.get("sigma_image_only", nan),
               g_model_shift=g.get("model_shift", nan), g_model_limited=bool(g.get("model_limited", False)),
               tau_true=truth["optical_thickness_views"][0], tau_fit=tau.get("value", nan),
               tau_sigma=tau.get("sigma", nan), tau_model_shift=tau.get("model_shift", nan),
               log10_1ma_true=math.log10(truth["one_minus_albedo"]),
               log10_1ma_fit=math.log10(max(1.0 - phys["albedo"], 1e-30)),
               corr_g_tau=rep["uncertainty_method"].get("correlations", {}).get("g~optical_thickness", nan),
               time_s=rep["time_s"], options=json.dumps(overrides))
    for v in range(cfg.num_views):
        name = "fit.exr" if v == 0 else f"fit_view{v}.exr"
        sc = view_scores(d, v, read_exr(out / name)["RGB"].astype(np.float64))
        row.update({f"{VIEW_NAMES[v]}_{k}": x for k, x in sc.items()})
    row["g_within_0.03"] = abs(row["g_error"]) < 0.03
    row["g_covered"] = abs(row["g_error"]) <= 2.0 * row["g_sigma"]
    row["tau_covered"] = abs(row["tau_fit"] - row["tau_true"]) <= 2.0 * row["tau_sigma"]
    write_atomic(out / "multiview_g.json", json.dumps(row, indent=1), fsync=False)
    print(json.dumps({k: (round(x, 4) if isinstance(x, float) else x) for k, x in row.items()}), flush=True)
    return row


def truth_loss(seed: int, sub: str = "fit", ns=(2, 6)) -> dict:
    """Is the fit's answer the model's preference or the optimiser's? The image loss (summed over the
    views, the fit's normalised l2) of the true cloud and optics and of the fitted scene, both under
    the fit's model (discrete ordinates n = 2, 6 sky elements) and under n = 6 -> <sub>/truth_loss.json."""
    from cloudfit.fit.views import load_views
    from cloudfit.fit.voxels import image_losses
    from cloudfit.scene import build_scene, load_scene

    d = OUT / f"seed{seed}"
    true_cfg, fit_cfg = load_scene(d / "scene.toml"), load_scene(d / sub / "fitted_scene.toml")
    views = load_views([d / f"view{i}.exr" for i in range(true_cfg.num_views)], scene=true_cfg)
    row: dict = dict(seed=seed, variant=sub)
    for n in ns:
        for name, cfg in (("truth", true_cfg), ("fit", fit_cfg)):
            grid = build_scene(cfg).density
            losses = image_losses(views, cfg, grid, ms_method="discrete_ordinates", sky_elements=6, ordinates_n=n)
            row[f"{name}_loss_n{n}"] = float(sum(losses))
    write_atomic(d / sub / "truth_loss.json", json.dumps(row, indent=1), fsync=False)
    print(json.dumps(row), flush=True)
    return row


def montage(seed: int, sub: str = "fit") -> Path | None:
    """The three views' side-by-side images (target | fit | difference) stacked ->
    docs/img/multiview_g_seed<k>[_<sub>].png."""
    from PIL import Image

    d = OUT / f"seed{seed}" / sub
    names = ["side_by_side.png"] + [f"side_by_side_view{v}.png" for v in (1, 2)]
    if not all((d / n).is_file() for n in names):
        return None
    ims = [Image.open(d / n).convert("RGB") for n in names]
    out = Image.new("RGB", (max(i.width for i in ims), sum(i.height for i in ims)), "white")
    y = 0
    for im in ims:
        out.paste(im, (0, y))
        y += im.height
    path = ROOT / "docs" / "img" / (f"multiview_g_seed{seed}.png" if sub == "fit" else f"multiview_g_seed{seed}_{sub}.png")
    out.save(path)
    return path


def write_rows(path: Path, rows: list) -> None:
    """Write ``rows`` (dicts) to the CSV at ``path`` atomically, the columns the union of their keys
    in first-seen order (a row without a column leaves it empty)."""
    fields = list(dict.fromkeys(k for r in rows for k in r))
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields, restval="")
            w.writeheader()
            w.writerows(rows)


def _csv_value(text: str):
    """A value of an earlier table's row: bool, int, float or the string."""
    if text in ("True", "False"):
        return text == "True"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def table(sub: str = "fit") -> None:
    """The variant's rows from out/ (its multiview_g.json and truth_loss.json), merged into the rows
    already in its docs/data table: a seed whose fit is not in this checkout's out/ keeps its row."""
    path = ROOT / "docs" / "data" / ("fit_multiview_g.csv" if sub == "fit" else f"fit_multiview_g_{sub}.csv")
    by_seed: dict[int, dict] = {}
    if path.is_file():
        with open(path, newline="") as f:
            for r in csv.DictReader(f):
                by_seed[int(r["seed"])] = {k: _csv_value(v) for k, v in r.items() if v != ""}
    for p in sorted(OUT.glob(f"seed*/{sub}/multiview_g.json")):
        r = json.loads(p.read_text())
        t = p.with_name("truth_loss.json")
        by_seed[int(r["seed"])] = {**r, **({k: v for k, v in json.loads(t.read_text()).items() if "loss" in k}
                                          if t.is_file() else {})}
    rows = [by_seed[k] for k in sorted(by_seed)]
    if not rows:
        return
    write_rows(path, rows)
    for r in rows:
        print(f"seed {r['seed']} ({r['phase'][:2]}, {r['sky']}): g {r['g_fit']:.3f} +- {r['g_sigma']:.3f} "
              f"(true {r['g_true']:.3f}, error {r['g_error']:+.3f}), tau {r['tau_fit']:.1f} +- {r['tau_sigma']:.1f} "
              f"(true {r['tau_true']:.1f}), 4x4 RMSE / floor "
              + " ".join(f"{r[f'{n}_rmse_4x4']:.3f}/{r[f'{n}_floor_4x4']:.3f}" for n in VIEW_NAMES)
              + f", {r['time_s']:.0f} s")
    n = len(rows)
    print(f"|g error| < 0.03: {sum(r['g_within_0.03'] for r in rows)}/{n}; g within 2 sigma: "
          f"{sum(r['g_covered'] for r in rows)}/{n}; tau within 2 sigma: {sum(r['tau_covered'] for r in rows)}/{n}")


def main() -> None:
    torch.set_num_threads(1)
    cmd = sys.argv[1] if len(sys.argv) > 1 else "table"
    seeds = [int(s) for s in sys.argv[2].split(",")] if len(sys.argv) > 2 and cmd != "table" else list(range(10))
    if cmd == "render":
        size = int(sys.argv[3]) if len(sys.argv) > 3 else 48
        spp = int(sys.argv[4]) if len(sys.argv) > 4 else 128
        import drjit as dr

        from cloudfit.mitsuba_export import mitsuba_module

        mitsuba_module()
        dr.set_thread_count(1)
        for s in seeds:
            render_cloud(s, size, spp)
        return
    sub = "fit"
    if cmd == "fit":
        overrides = {}
        for kv in sys.argv[3:]:
            k, v = kv.split("=", 1)
            if k == "sub":
                sub = v
                continue
            overrides[k] = json.loads(v)
        for s in seeds:
            fit_cloud(s, overrides, sub)
    elif cmd == "truth":
        sub = sys.argv[3] if len(sys.argv) > 3 else "fit"
        ns = tuple(int(n) for n in sys.argv[4].split(",")) if len(sys.argv) > 4 else (2, 6)
        for s in seeds:
            truth_loss(s, sub, ns)
    elif cmd == "montage":
        sub = sys.argv[3] if len(sys.argv) > 3 else "fit"
        for s in seeds:
            print(montage(s, sub))
        return
    elif cmd == "table" and len(sys.argv) > 2:
        sub = sys.argv[2]
    table(sub)


if __name__ == "__main__":
    main()
