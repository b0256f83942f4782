"""Several views of one cloud: how well does the fit recover the 3-D extinction field from 1, 2, 3,
5 and 9 views of targets rendered by Mitsuba 3 volpath (not by the fit's model)?

Per cloud (seed), in out/tomography/seed<k>/:
    view<i>.exr   Mitsuba volpath, mean of two independent halves (halves<i>.npz); alpha =
                  1 - exp(-tau) of the true density along the camera rays (the cloud mask only)
    scene.toml    the scene with its nine [[camera]] tables and the true metaballs
    truth.json    optics, optical thickness along view 0, spp, Mitsuba time
    fit<n>/       the fit of the first n views (report.json, fitted_scene.toml, ...)

Clouds: ``random_cloud_scene`` (5-20 balls), optical thickness along view 0 (median over alpha > 0.5)
set to ``TAU`` (default 15: the issue asks for clouds of optical thickness <= 30; AT3D reports < 20 %
error below a maximum optical depth of 17), Henyey-Greenstein g 0.85, albedo 0.999, sun 40 deg high
at azimuth 300 deg, dim constant sky. Views: nine cameras 6 km from the cloud on a ring at 40 deg
spacing, alternately 1.2 km and 3.5 km high (looking slightly up and down); subsets 1: [0], 2: [0, 4],
3: [0, 3, 6], 5: [0, 2, 4, 6, 8], 9: all.

The fit: the default options (full model, priors on, g and albedo free) but ``iters`` and image size
from the command line. Metric: ``cloudfit.fit.views.density_volume_error``: relative RMSE and bias
of extinction x density on one 64^3 grid around both clouds (voxels where either is non-zero).

    python experiments/fit_tomography.py render [seeds] [size] [spp_per_half]
    python experiments/fit_tomography.py fit [seeds] [views] [iters]     # e.g. fit 0 1,3,5 60,80,30
    python experiments/fit_tomography.py voxels|voxels_thin [seeds] [views] [iters] [resolution] [ms_method]
                            [smooth_weight] [optimizer] [lr] [sub=NAME] [discrepancy=1] [ordinates_n=N]
    python experiments/fit_tomography.py render_self [seeds]            # the same views rendered by cloudfit
    python experiments/fit_tomography.py render_thin [seeds] [size] [spp_per_half] [tau_max]
                            # AT3D's regime: the same clouds thinned to a largest optical thickness along view 0
                            # of tau_max (17), views 0, 2, 3, 4, 6, 8 -> out/tomography/thin<k>/; fit_thin fits them
    python experiments/fit_tomography.py fit_self [seeds] [views] [iters] [key=value ...] [sub=NAME]
                            # fits of those (out/tomography/self<k>/fit<n><NAME>/; also for fit: FitOptions overrides)
    python experiments/fit_tomography.py depth_split all|[seeds]        # the error split by depth from the views
    python experiments/fit_tomography.py table                          # -> docs/data/fit_tomography.csv

``voxels``: the metaball fit of n views (fit<n>/fitted_scene.toml; skipped when absent) voxelised on
``resolution`` (default 28) cubic voxels along the longest axis with 3 empty voxels of margin, then
refined voxel by voxel against the same view EXRs (``cloudfit.fit.voxels.refine_voxels``; defaults:
Adam lr 0.2, 20 iterations, smoothness weight 0.1, orders >= 2 by discrete ordinates n = 2 as the
metaball fit's last stage, 6 sky elements; g, albedo, extinction, sun, sky and exposure fixed at the
metaball fit's) -> voxels<n>/tomography.json (``grid_volume_error``: the same metric on the voxel
grid; also the metaball init's and the truth's own error on that grid, the image losses of the
init, the result and the truth, and the 3-D error every 5 evaluations) and voxels<n>/density.npz.
The table gets a column ``method`` (metaballs / voxels).

One torch thread and one Dr.Jit thread per process.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cloudfit.fit.targets import random_cloud_scene  # noqa: E402
from cloudfit.fit.views import orbit_cameras  # noqa: E402

OUT = ROOT / "out" / "tomography"
SUBSETS = {1: [0], 2: [0, 4], 3: [0, 3, 6], 5: [0, 2, 4, 6, 8], 9: list(range(9))}
TAU = 15.0
TAU_MAX = 17.0  # render_thin: AT3D states < 20 % below a maximum optical depth of 17
THIN_VIEWS = [0, 2, 3, 4, 6, 8]  # render_thin renders the views of the 1-, 3- and 5-view subsets only


def cameras(size: int) -> list:
    cams = orbit_cameras(9, span_deg=320.0, size=size, start_deg=-90.0 + 160.0)
    for i, c in enumerate(cams):
        c["position"][2] = 1.2 if i % 2 == 0 else 3.5
    return cams


def view_tau(sd: dict, view: int = 0) -> tuple[np.ndarray, float]:
    from acceptance_targets import view_optical_depth

    return view_optical_depth(sd, view)


def scene_for(seed: int, size: int, tau_max: float | None = None) -> dict:
    """The cloud of ``seed`` with its nine cameras; its extinction set so that the median optical
    thickness along view 0 is TAU, or, with ``tau_max``, so that the largest is ``tau_max``."""
    sd = random_cloud_scene(seed, size=size, resolution=40)
    sd["camera"] = cameras(size)
    sd["medium"].update(g=0.85, albedo=0.999, phase="henyey_greenstein", rayleigh_fraction=0.0)
    sd["sun"].update(elevation_deg=40.0, azimuth_deg=300.0)
    tau, tau0 = view_tau(sd)
    scale = TAU / tau0 if tau_max is None else tau_max / float(tau.max())
    sd["medium"]["extinction_scale"] = float(sd["medium"]["extinction_scale"] * scale)
    return sd


def render_cloud(seed: int, size: int, spp: int, prefix: str = "seed", tau_max: float | None = None,
                 views: list | None = None) -> Path:
    """Mitsuba views of the cloud of ``seed`` into out/tomography/<prefix><seed>/ (``views``: which of
    the nine, default all; ``tau_max``: see ``scene_for``)."""
    import tomli_w

    from cloudfit.imageio import write_exr
    from cloudfit.mitsuba_export import mitsuba_module, render_mitsuba
    from cloudfit.scene import build_scene, parse_scene

    d = OUT / f"{prefix}{seed}"
    d.mkdir(parents=True, exist_ok=True)
    sd = scene_for(seed, size, tau_max)
    if not (d / "scene.toml").is_file():
        (d / "scene.toml").write_text(tomli_w.dumps(sd), encoding="utf-8")
    cfg = parse_scene(sd)
    seconds = 0.0
    for v in range(cfg.num_views) if views is None else views:
        if (d / f"view{v}.exr").is_file():
            continue
        st = build_scene(cfg.view(v))
        t0 = time.perf_counter()
        halves = [render_mitsuba(st.density, st.medium, st.sun, st.sky, st.camera, spp=spp,
                                 seed=90_000 + 100 * seed + 2 * v + k) for k in range(2)]
        seconds += time.perf_counter() - t0
        tau, _ = view_tau(sd, v)
        np.savez(d / f"halves{v}.npz", a=halves[0], b=halves[1])
        write_exr(d / f"view{v}.exr", 0.5 * (halves[0] + halves[1]), 1.0 - np.exp(-tau))
        print(f"seed{seed} view{v}: {time.perf_counter() - t0:.0f} s", flush=True)
    if not (d / "truth.json").is_file():
        tau_px, tau_med = view_tau(sd)
        truth = dict(seed=seed, g=sd["medium"]["g"], albedo=sd["medium"]["albedo"], phase=sd["medium"]["phase"],
                     optical_thickness_view0=tau_med, max_optical_thickness_view0=float(tau_px.max()),
                     extinction_scale=sd["medium"]["extinction_scale"],
                     n_balls=len(sd["density"]["metaballs"]), spp=2 * spp, size=size,
                     mitsuba_variant=mitsuba_module().variant(), mitsuba_seconds=seconds)
        (d / "truth.json").write_text(json.dumps(truth, indent=1), encoding="utf-8")
    return d


def render_self(seed: int, noise: float = 0.01) -> Path:
    """The same cloud and views rendered by cloudfit itself, with the model of a five-view fit's last
    stage (``cloudfit.fit.setup.final_render_settings``: discrete ordinates n = 4, its sky elements),
    plus Gaussian noise of ``noise`` x the cloud's mean radiance per pixel (seeded): a target the fit's
    model can match exactly, to tell the fit's own limits from the model's error against Mitsuba."""
    from cloudfit.fit import FitOptions
    from cloudfit.fit.setup import final_render_settings, fit_render_settings
    from cloudfit.imageio import write_exr
    from cloudfit.scene import build_scene, load_scene
    from forward.render import render

    src, d = OUT / f"seed{seed}", OUT / f"self{seed}"
    d.mkdir(parents=True, exist_ok=True)
    (d / "scene.toml").write_text((src / "scene.toml").read_text(encoding="utf-8"), encoding="utf-8")
    cfg = load_scene(d / "scene.toml")
    opts = FitOptions()
    rng = np.random.default_rng(7_000 + seed)
    for v in range(cfg.num_views):
        if (d / f"view{v}.exr").is_file():
            continue
        st = build_scene(cfg.view(v))
        settings = final_render_settings(fit_render_settings(st.settings, opts, st.sky), opts, num_views=5)
        with torch.no_grad():
            res = render(st.density, st.medium, st.sun, st.sky, st.camera, settings)
        img = res.radiance.double().numpy()
        alpha = res.alpha.double().numpy()
        scale = float(img[alpha > 0.5].mean()) if (alpha > 0.5).any() else float(img.mean())
        write_exr(d / f"view{v}.exr", img + noise * scale * rng.standard_normal(img.shape), alpha)
        print(f"self{seed} view{v}: {settings.multiple_scattering} n = {settings.ordinates_n}", flush=True)
    truth = json.loads((src / "truth.json").read_text())
    truth.update(target="cloudfit", noise=noise, mitsuba_seconds=0.0)
    (d / "truth.json").write_text(json.dumps(truth, indent=1), encoding="utf-8")
    return d


def fit_cloud(seed: int, n_views: int, iters: list, prefix: str = "seed", overrides: dict | None = None,
              tag: str = "") -> dict:
    from cloudfit.fit import FitOptions, fit
    from cloudfit.fit.views import density_volume_error, load_views
    from cloudfit.scene import load_scene

    d = OUT / f"{prefix}{seed}"
    cfg = load_scene(d / "scene.toml")
    idx = SUBSETS[n_views]
    import dataclasses

    sub = dataclasses.replace(cfg, camera=cfg.cameras[idx[0]], cameras=[cfg.cameras[i] for i in idx])
    views = load_views([d / f"view{i}.exr" for i in idx], scene=sub)
    opts = FitOptions(**{"iters": list(iters), "levels": len(iters) - 1, "time_limit_s": 0, **(overrides or {})})
    out = d / f"fit{n_views}{tag}"
    t0 = time.perf_counter()
    res = fit(views if len(views) > 1 else views[0], opts, outdir=out, resume=True, progress=False)
    seconds = time.perf_counter() - t0
    truth = json.loads((d / "truth.json").read_text())
    balls = cfg.density.metaballs
    true = ([b["centre"] for b in balls], [b["radius"] for b in balls], [b["density"] for b in balls])
    s = res.state
    err = density_volume_error((s.centres, s.radii, s.densities), true, float(s.extinction_scale),
                               truth["extinction_scale"])
    unc = res.uncertainty
    row = dict(seed=seed, target=truth.get("target", "mitsuba"), cloud_set=prefix, views=n_views, variant=tag or "default",
               overrides=json.dumps(overrides or {}), status=res.status.name, balls=res.num_balls, true_balls=truth["n_balls"],
               density_rel_rmse=err["rel_rmse"], density_bias=err["bias"],
               tau_view0=unc.get("optical_thickness", {}).get("value", float("nan")),
               tau_view0_sigma=unc.get("optical_thickness", {}).get("sigma", float("nan")),
               true_tau_view0=truth["optical_thickness_view0"], g=float(s.g),
               g_sigma=unc.get("g", {}).get("sigma", float("nan")), true_g=truth["g"],
               worst_view_cloud_rel_rmse=res.metrics["cloud_rel_rmse"], fit_s=seconds)
    row.update(depth_split(d, out, n_views))
    (out / "tomography.json").write_text(json.dumps(row, indent=1), encoding="utf-8")
    print(json.dumps(row), flush=True)
    return row


def depth_split(d: Path, fit_dir: Path, n_views: int, tau_split: float = 5.0) -> dict:
    """The 3-D error split by how deep each voxel sits from the views (``cloudfit.fit.visibility``):
    on the 64^3 grid of ``density_volume_error``, the views' optical depth to every voxel in the true
    field, the error over the voxels within ``tau_split`` of some view ("seen") and beyond it from
    every view ("hidden"), the hidden share of the true and of the fitted cloud (the latter in its own
    field: what the fit reports without the truth), and the true cloud's largest optical depth from
    view 0 (AT3D's < 20 % is stated below a maximum optical depth of 17)."""
    from cloudfit.fit.visibility import hidden_fraction, split_error, view_optical_depth
    from cloudfit.scene import build_scene, load_scene
    from forward.metaballs import grid_spec_for_metaballs, voxelize_metaballs

    truth = json.loads((d / "truth.json").read_text())
    cfg, fitted = load_scene(d / "scene.toml"), load_scene(fit_dir / "fitted_scene.toml")

    def balls(c):
        b = c.density.metaballs
        return tuple(torch.tensor(v, dtype=torch.float64) for v in
                     ([x["centre"] for x in b], [x["radius"] for x in b], [x["density"] for x in b]))

    ct, rt, dt = balls(cfg)
    cf, rf, df = balls(fitted)
    spec = grid_spec_for_metaballs(torch.cat([cf, ct]), torch.cat([rf, rt]), 64, 1.0)
    with torch.no_grad():
        bt = truth["extinction_scale"] * voxelize_metaballs(ct, rt, dt, spec)
        bf = float(fitted.medium.extinction_scale) * voxelize_metaballs(cf, rf, df, spec)
    cams = [build_scene(cfg.view(i)).camera for i in SUBSETS[n_views]]
    tau_true = view_optical_depth(bt, spec, cams)
    seen, hidden = split_error(bf, bt, tau_true, (0.0, tau_split, float("inf")))
    tau0 = view_optical_depth(bt, spec, cams[:1])
    return dict(tau_split=tau_split, rel_rmse_seen=seen["rel_rmse"], bias_seen=seen["bias"],
                rel_rmse_hidden=hidden["rel_rmse"], bias_hidden=hidden["bias"], hidden_error_share=hidden["error_share"],
                true_hidden_share=hidden["true_share"],
                fit_hidden_share=hidden_fraction(bf, view_optical_depth(bf, spec, cams), tau_split),
                true_max_tau_view0=float(tau0[bt > 0].max()))


def add_depth_split(paths: list) -> None:
    """``depth_split`` for finished fits (their tomography.json updated in place, atomically)."""
    from cloudfit.fsutil import write_atomic

    for p in paths:
        row = json.loads(p.read_text())
        fit_dir = p.parent
        row.update(depth_split(fit_dir.parent, fit_dir, int(row["views"])))
        write_atomic(p, json.dumps(row, indent=1))
        print(f"{fit_dir}: seen {row['rel_rmse_seen']:.1%} / {row['bias_seen']:+.1%}, hidden {row['rel_rmse_hidden']:.1%} / "
              f"{row['bias_hidden']:+.1%} ({row['true_hidden_share']:.0%} of the truth, fit says "
              f"{row['fit_hidden_share']:.0%}), max tau view 0 {row['true_max_tau_view0']:.1f}", flush=True)


def voxel_cloud(seed: int, n_views: int, iters: int = 20, resolution: int = 28,
                ms_method: str = "discrete_ordinates", smooth_weight: float = 0.1, optimizer: str = "adam",
                lr: float = 0.2, prefix: str = "seed", tag: str = "", discrepancy: bool = False,
                ordinates_n: int = 2) -> dict | None:
    """Voxel refinement of the metaball fit out/tomography/<prefix><seed>/fit<n_views><tag>/ ->
    voxels<n_views><tag>/ (``discrepancy``: stopped where the image loss reaches the targets' noise
    loss from their two halves, ``voxels.noise_image_loss`` -> voxels<n_views><tag>_dp/)."""
    import dataclasses

    from cloudfit.fit.views import load_views
    from cloudfit.fit.voxels import grid_volume_error, image_losses, refine_voxels, voxel_init
    from cloudfit.scene import load_metaball_arrays, load_scene

    d = OUT / f"{prefix}{seed}"
    fit_dir = d / f"fit{n_views}{tag}"
    fitted = fit_dir / "fitted_scene.toml"
    if not fitted.is_file():
        print(f"{prefix}{seed} views {n_views}: no metaball fit ({fitted} absent), skipped", flush=True)
        return None
    cfg = load_scene(d / "scene.toml")
    idx = SUBSETS[n_views]
    sub = dataclasses.replace(cfg, camera=cfg.cameras[idx[0]], cameras=[cfg.cameras[i] for i in idx])
    views = load_views([d / f"view{i}.exr" for i in idx], scene=sub)
    fcfg = load_scene(fitted)
    report = json.loads((fit_dir / "report.json").read_text())
    exposure = float(report.get("physical", {}).get("exposure_stops", 0.0))
    truth = json.loads((d / "truth.json").read_text())
    balls = cfg.density.metaballs
    true = ([b["centre"] for b in balls], [b["radius"] for b in balls], [b["density"] for b in balls])
    ext_fit, ext_true = float(fcfg.medium.extinction_scale), float(truth["extinction_scale"])
    init = voxel_init(load_metaball_arrays(fcfg), resolution=resolution, margin_voxels=3.0)
    kw = dict(ms_method=ms_method, sky_elements=6, ordinates_n=ordinates_n, exposure_stops=exposure)
    # the truth on the same grid: what the grid can represent, and its own image losses (noise + model)
    from forward.grid import DensityGrid
    from forward.metaballs import voxelize_metaballs

    tb = [torch.as_tensor(np.asarray(a, dtype=np.float64)) for a in true]
    true_grid = DensityGrid((voxelize_metaballs(tb[0].reshape(-1, 3), tb[1], tb[2], init.spec)
                             * ext_true / ext_fit).float(), init.spec)
    true_loss = sum(image_losses(views, fcfg, true_grid, **kw))
    curve = []  # the 3-D error along the way (every 5 evaluations): is there a better point to stop at?

    def progress(h, rho):
        if h["evaluation"] % 5 == 0:
            e = grid_volume_error(DensityGrid(rho, init.spec), true, ext_fit, ext_true)
            curve.append([h["evaluation"], round(h["image_loss"], 4), round(e["rel_rmse"], 4), round(e["bias"], 4)])

    noise_loss = None
    if discrepancy:
        from cloudfit.fit.voxels import noise_image_loss

        halves = [np.load(d / f"halves{i}.npz") for i in idx]
        noise_loss = noise_image_loss(views, [0.5 * (h["a"] - h["b"]) for h in halves])
    res = refine_voxels(views, fcfg, init, iters=iters, smooth_weight=smooth_weight, optimizer=optimizer, lr=lr,
                        progress=progress, noise_loss=noise_loss, **kw)
    e_init = grid_volume_error(init, true, ext_fit, ext_true)
    e_true = grid_volume_error(true_grid, true, ext_fit, ext_true)
    err = grid_volume_error(res.density, true, ext_fit, ext_true)
    meta = json.loads((fit_dir / "tomography.json").read_text()) if (fit_dir / "tomography.json").is_file() else {}
    row = dict(seed=seed, target=truth.get("target", "mitsuba"), cloud_set=prefix, views=n_views, variant=tag or "default",
               method="voxels", status="max_iterations",
               density_rel_rmse=err["rel_rmse"], density_bias=err["bias"],
               init_rel_rmse=e_init["rel_rmse"], init_bias=e_init["bias"],
               truth_on_grid_rel_rmse=e_true["rel_rmse"], truth_on_grid_bias=e_true["bias"],
               image_loss_init=res.info["initial_image_loss"], image_loss=res.image_loss,
               image_loss_truth=true_loss, true_tau_view0=truth["optical_thickness_view0"],
               g=float(fcfg.medium.g), true_g=truth["g"], grid="x".join(map(str, init.spec.shape)),
               iters=iters, ms_method=ms_method, carved_voxels=res.info["carved_voxels"],
               smooth_weight=smooth_weight, optimizer=optimizer, lr=lr, evaluations=len(res.history),
               fit_s=res.time_s, metaball_fit_s=meta.get("fit_s", float("nan")), noise_loss=noise_loss,
               ordinates_n=ordinates_n,
               stopped_by=res.info["stopped_by"], curve_evaluation_imageloss_rmse_bias=curve)
    out = d / f"voxels{n_views}{tag}{'_dp' if discrepancy else ''}{f'_n{ordinates_n}' if ordinates_n != 2 else ''}"
    out.mkdir(exist_ok=True)
    np.savez(out / "density.npz", density=res.density.values.numpy(), lower=np.array(init.spec.lower),
             upper=np.array(init.spec.upper), carved=res.carved.numpy(),
             loss=np.array(res.loss_history), image_loss=np.array([h["image_loss"] for h in res.history]))
    (out / "tomography.json").write_text(json.dumps(row, indent=1), encoding="utf-8")
    print(json.dumps(row), flush=True)
    return row


def table() -> None:
    rows = []
    for p in (sorted(OUT.glob("seed*/fit*/tomography.json")) + sorted(OUT.glob("self*/fit*/tomography.json"))
              + sorted(OUT.glob("thin*/fit*/tomography.json"))):
        r = json.loads(p.read_text())
        rows.append({"method": "metaballs", **r})
    # the csv leaves the per-iteration curve out
    for p in sorted(OUT.glob("seed*/voxels*/tomography.json")) + sorted(OUT.glob("thin*/voxels*/tomography.json")):
        rows.append({k: v for k, v in json.loads(p.read_text()).items() if not isinstance(v, list)})
    rows.sort(key=lambda r: (r.get("target", "mitsuba"), r["seed"], r["views"], r["method"] != "metaballs"))
    path = ROOT / "docs" / "data" / "fit_tomography.csv"
    if rows:
        fields = list(dict.fromkeys(["seed", "target", "views", "method"] + [k for r in rows for k in r]))
        with path.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields, restval="")
            w.writeheader()
            w.writerows(rows)
    for r in rows:
        if r["method"] == "voxels":
            print(f"seed {r['seed']} views {r['views']} voxels: density rel RMSE {r['density_rel_rmse']:.1%}, bias "
                  f"{r['density_bias']:+.1%} (init {r['init_rel_rmse']:.1%} / {r['init_bias']:+.1%}, truth on the grid "
                  f"{r['truth_on_grid_rel_rmse']:.1%}), image loss {r['image_loss_init']:.3f} -> {r['image_loss']:.3f} "
                  f"(truth {r['image_loss_truth']:.3f}), {r['fit_s']:.0f} s")
            continue
        print(f"{r.get('target', 'mitsuba')} {r.get('cloud_set', 'seed')}{r['seed']} views {r['views']} {r.get('variant', '')}: "
              f"density rel RMSE {r['density_rel_rmse']:.1%}, bias "
              f"{r['density_bias']:+.1%}, tau0 {r['tau_view0']:.1f} (true {r['true_tau_view0']:.1f}), g {r['g']:.3f}, "
              f"worst view cloud RMSE {r['worst_view_cloud_rel_rmse']:.1%}, {r['fit_s']:.0f} s")


def main() -> None:
    torch.set_num_threads(1)
    cmd = sys.argv[1] if len(sys.argv) > 1 else "table"
    seeds = [int(s) for s in sys.argv[2].split(",")] if len(sys.argv) > 2 and sys.argv[2] != "all" else [0]
    if cmd == "render":
        size = int(sys.argv[3]) if len(sys.argv) > 3 else 48
        spp = int(sys.argv[4]) if len(sys.argv) > 4 else 16
        import drjit as dr

        from cloudfit.mitsuba_export import mitsuba_module

        mitsuba_module()
        dr.set_thread_count(1)
        for s in seeds:
            render_cloud(s, size, spp)
    elif cmd == "render_thin":  # AT3D's regime: the largest optical thickness along view 0 set to TAU_MAX
        size = int(sys.argv[3]) if len(sys.argv) > 3 else 48
        spp = int(sys.argv[4]) if len(sys.argv) > 4 else 128
        tau_max = float(sys.argv[5]) if len(sys.argv) > 5 else TAU_MAX
        import drjit as dr

        from cloudfit.mitsuba_export import mitsuba_module

        mitsuba_module()
        dr.set_thread_count(1)
        for s in seeds:
            render_cloud(s, size, spp, prefix="thin", tau_max=tau_max, views=THIN_VIEWS)
    elif cmd == "render_self":
        for s in seeds:
            render_self(s)
    elif cmd in ("fit", "fit_self", "fit_thin"):
        views = [int(v) for v in sys.argv[3].split(",")] if len(sys.argv) > 3 else [1, 2, 3, 5, 9]
        iters = [int(v) for v in sys.argv[4].split(",")] if len(sys.argv) > 4 else [100, 120, 30]
        # then FitOptions overrides key=value (values as JSON where they parse) and sub=NAME (fit<n><NAME>/)
        extra = dict(a.split("=", 1) for a in sys.argv[5:])
        sub = extra.pop("sub", "")
        overrides = {}
        for k, v in extra.items():
            try:
                overrides[k] = json.loads(v)
            except json.JSONDecodeError:
                overrides[k] = v
        for s in seeds:
            for n in views:
                fit_cloud(s, n, iters, prefix={"fit": "seed", "fit_self": "self", "fit_thin": "thin"}[cmd],
                          overrides=overrides, tag=sub)
    elif cmd == "depth_split":  # python experiments/fit_tomography.py depth_split all (or seeds): finished fits
        folders = [OUT] if sys.argv[2:3] == ["all"] else [OUT / f"{pre}{s}" for s in seeds for pre in ("seed", "self", "thin")]
        paths = [p for f in folders for p in sorted(f.glob("fit*/tomography.json" if f != OUT else "*/fit*/tomography.json"))]
        add_depth_split(paths)
    elif cmd in ("voxels", "voxels_thin"):  # then optionally sub=NAME: start from fit<n><NAME>/
        views = [int(v) for v in sys.argv[3].split(",")] if len(sys.argv) > 3 else [1, 2, 3, 5, 9]
        iters = int(sys.argv[4]) if len(sys.argv) > 4 else 20
        resolution = int(sys.argv[5]) if len(sys.argv) > 5 else 28
        ms_method = sys.argv[6] if len(sys.argv) > 6 else "discrete_ordinates"
        smooth_weight = float(sys.argv[7]) if len(sys.argv) > 7 else 0.1
        optimizer = sys.argv[8] if len(sys.argv) > 8 else "adam"
        lr = float(sys.argv[9]) if len(sys.argv) > 9 else 0.2
        opts = dict(a.split("=", 1) for a in sys.argv[10:])  # sub=NAME, discrepancy=1
        for s in seeds:
            for n in views:
                voxel_cloud(s, n, iters, resolution, ms_method, smooth_weight, optimizer, lr,
                            prefix="thin" if cmd == "voxels_thin" else "seed", tag=opts.get("sub", ""),
                            discrepancy=opts.get("discrepancy", "0") == "1", ordinates_n=int(opts.get("ordinates_n", 2)))
    table()


if __name__ == "__main__":
    main()
