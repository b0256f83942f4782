"""Outputs of a fit (all written atomically into OUTDIR):

* ``fitted_scene.toml``: a scene usable by ``cloudfit render`` (balls inline; exposure and white
  balance folded into the sun irradiance, and into the sky radiance where the scene's sky is in
  the fitted image's units);
* ``fitted_density.npz`` and ``fitted_scene_texture.toml`` where the voxel texture round ran
  (``cloudfit.fit.texture``): its density grid and a scene rendering it (``fit.exr`` is its image);
* ``fit.exr`` (linear RGB + alpha) and ``fit.png`` (sRGB, same exposure as the target preview);
* ``side_by_side.png``: target | fit | |fit - target| x 4 (and, for targets with ignored pixels,
  the loss weight);
* ``convergence.png``: loss against iteration and against wall time, stage boundaries marked;
* ``report.json``: status (name and readable message), solver message, final loss, metrics, time,
  iterations, grow/prune log, and every free parameter with its 1-sigma from J^T J.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cloudfit.imageio import atomic_path, auto_exposure, linear_to_srgb, write_exr, write_png_preview


def _f(x) -> float:
    return float(x.detach().double()) if isinstance(x, torch.Tensor) else float(x)


def _camera_dict(cam) -> dict:
    return {"position": cam.position.double().tolist(), "look_at": cam.look_at.double().tolist(),
            "up": cam.up.double().tolist(), "fov_deg": float(cam.fov_y_deg), "width": int(cam.width),
            "height": int(cam.height)}


def fitted_scene_dict(result, target, model, views=None) -> dict:
    """Scene dictionary (validated by cloudfit.scene.parse_scene) of the fitted cloud."""
    from forward.lights import ConstantSky

    s = result.state
    gain = (2.0 ** _f(s.exposure_stops)) * s.wb_gains().double().numpy()
    cam = model.camera
    balls = [dict(centre=[float(v) for v in c], radius=float(r), density=float(d))
             for c, r, d in zip(s.centres.double().tolist(), s.radii.double().tolist(), s.densities.double().tolist(),
                                strict=True)]
    sun_dir = model.sun_for(s).direction.double()
    sun_dir = (sun_dir / sun_dir.norm()).tolist()
    irr = (model.sun_irradiance.double().numpy() * gain).tolist()
    out: dict[str, Any] = {
        "density": {"metaballs": balls, "resolution": int(model.resolution), "margin_voxels": float(model.margin_voxels)},
        "medium": {"extinction_scale": _f(s.extinction_scale), "albedo": min(_f(s.albedo), 1.0), "phase": model.phase_model,
                   "g": _f(s.g), "rayleigh_fraction": float(model.rayleigh_fraction)},
        "sun": {"direction": [float(v) for v in sun_dir], "irradiance": [max(float(v), 0.0) for v in irr]},
        "camera": _camera_dict(cam),
    }
    if views and len(views) > 1:  # one [[camera]] per view
        out["camera"] = [_camera_dict(m.camera) for _, m in views]
    if isinstance(model.sky, ConstantSky):
        sky_gain = _f(s.sky_scale) * (gain if model.background == "scene" else np.ones(3))
        rad = (model.sky.radiance.double().numpy() * sky_gain).tolist()
        out["sky"] = {"model": "constant", "radiance": [max(float(v), 0.0) for v in rad]}
        if model.sky.ground_radiance is not None:
            out["sky"]["ground_radiance"] = [max(float(v), 0.0) for v in (model.sky.ground_radiance.double().numpy() * sky_gain)]
    elif target.scene_cfg is not None:
        out["sky"] = target.scene_cfg.to_dict()["sky"]
    if target.scene_cfg is not None:
        out["render"] = target.scene_cfg.to_dict()["render"]
    else:
        st = model.settings
        out["render"] = {"step_voxels": float(st.step_voxels), "multiple_scattering": st.multiple_scattering,
                         "sky_elements": int(st.sky_elements)}
    return out


def _panel(rgb: np.ndarray, exposure: float) -> np.ndarray:
    return (linear_to_srgb(np.asarray(rgb, np.float64) * 2.0 ** exposure) * 255 + 0.5).astype(np.uint8)


def side_by_side(path, target_img, fit_img, weight=None, labels=("target", "fit", "|fit - target| x 4")) -> Path:
    from PIL import Image, ImageDraw

    exp = auto_exposure(target_img)
    panels = [_panel(target_img, exp), _panel(fit_img, exp), _panel(np.abs(fit_img - target_img) * 4.0, exp)]
    labels = list(labels)
    if weight is not None and (weight < 1).any():
        panels.append((np.repeat(np.clip(weight, 0, 1)[..., None], 3, -1) * 255).astype(np.uint8))
        labels.append("loss weight")
    H, W = target_img.shape[:2]
    scale = max(1, 256 // max(H, W))
    pad, top = 4, 16
    canvas = Image.new("RGB", (len(panels) * (W * scale + pad) + pad, H * scale + top + pad), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    # labels are the caller's: as before, a panel past the last label (or a label past the last panel)
    # is left out
    for i, (p, lab) in enumerate(zip(panels, labels, strict=False)):
        im = Image.fromarray(p).resize((W * scale, H * scale), Image.Resampling.NEAREST)
        x = pad + i * (W * scale + pad)
        canvas.paste(im, (x, top))
        draw.text((x + 2, 2), lab, fill=(0, 0, 0))
    with atomic_path(path) as tmp:
        canvas.save(tmp, format="PNG", optimize=True)
    return Path(path)


def convergence_plot(path, history: list, title: str = "") -> Path:
    # an object-oriented Figure with its own Agg canvas: the caller's pyplot backend (Jupyter's
    # inline one, say) is neither switched nor given a figure to show
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 3.2))
    axes = fig.subplots(1, 2)
    if history:
        it = [h["iteration"] for h in history]
        t = [h["time_s"] for h in history]
        loss = [max(h["loss"], 1e-30) for h in history]
        axes[0].semilogy(it, loss, lw=1.2)
        axes[1].semilogy(t, loss, lw=1.2)
        stages = [h["stage"] for h in history]
        for i in range(1, len(stages)):
            if stages[i] != stages[i - 1]:
                axes[0].axvline(it[i], color="0.7", lw=0.8, ls="--")
                axes[1].axvline(t[i], color="0.7", lw=0.8, ls="--")
    axes[0].set_xlabel("iteration")
    axes[1].set_xlabel("wall time (s)")
    for a in axes:
        a.set_ylabel("loss")
        a.grid(True, which="both", alpha=0.3)
    fig.suptitle(title or "convergence (dashed: next pyramid stage)", fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    return Path(path)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else (None if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, torch.Tensor):
        return _jsonable(x.detach().double().tolist())
    if isinstance(x, Path):
        return str(x)
    return x


def report_dict(result, target, options) -> dict:
    d = dict(
        status=result.status.name, message=result.message, success=result.success, solver=result.solver,
        solver_message=result.solver_message, final_loss=result.loss, time_s=result.time_s,
        iterations=result.iterations, evaluations=result.evaluations, balls=result.num_balls, metrics=result.metrics,
        structure=result.structure, target=dict(path=str(target.path), kind=target.kind, width=target.width,
                                                 height=target.height, cloud_fraction=target.cloud_fraction,
                                                 info=target.info),
        options=options.to_dict(), info={k: v for k, v in result.info.items() if k != "target"},
    )
    if result.state is not None:
        s = result.state
        d["physical"] = dict(g=_f(s.g), albedo=_f(s.albedo), extinction_scale=_f(s.extinction_scale),
                             sun_elevation_deg=_f(s.sun_elevation_deg), sun_azimuth_deg=_f(s.sun_azimuth_deg),
                             exposure_stops=_f(s.exposure_stops), white_balance_log2=s.white_balance.tolist(),
                             sky_scale=_f(s.sky_scale))
    d["parameters"] = {k: v for k, v in result.uncertainty.items() if k != "_meta"}
    d["uncertainty_method"] = dict(result.uncertainty.get("_meta", {}))
    d["uncertainty_method"].setdefault("note", "sigma: posterior 1-sigma (with the priors; 'inf' = not identified) and, "
                                       "with the model check, its model_shift in quadrature (sigma_laplace: the "
                                       "posterior's alone); sigma_iid: the posterior with independent residuals; "
                                       "sigma_image_only: without the priors")
    if target.truth is not None:
        d["truth"] = {k: v for k, v in target.truth.items() if k != "metaballs"}
    d["history"] = result.history
    return _jsonable(d)


def write_report(result, target, options, outdir, model, views=None) -> dict:
    """Write every output file; returns {name: path}. ``views``: [(target, model)] of a multi-view
    fit (view 0 first): views 1.. get ``fit_view{i}.exr`` and ``side_by_side_view{i}.png``."""
    import tomli_w

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    if result.state is not None and model is not None and result.fit_image is not None:
        from cloudfit.scene import parse_scene

        scene = fitted_scene_dict(result, target, model, views)
        parse_scene(scene, file="fitted_scene.toml")  # validate before writing
        with atomic_path(out / "fitted_scene.toml") as tmp:
            Path(tmp).write_text("# written by cloudfit fit: the fitted cloud (render it with `cloudfit render`)\n"
                                 + tomli_w.dumps(scene))
        paths["scene"] = out / "fitted_scene.toml"
        if result.texture_density is not None:  # the voxel texture round's cloud: its grid and a scene for it
            from cloudfit.gridio import save_density_grid

            tex = result.texture_density
            scene_t = dict(scene, density={"grid_file": "fitted_density.npz"})
            parse_scene(scene_t, file="fitted_scene_texture.toml", base_dir=out)  # validate before writing either
            save_density_grid(out / "fitted_density.npz", tex.values.detach().double().cpu().numpy(), tex.spec.lower,
                              tex.spec.upper)
            with atomic_path(out / "fitted_scene_texture.toml") as tmp:
                Path(tmp).write_text("# written by cloudfit fit: the fitted cloud after the voxel texture round (fit.exr is "
                                     "its image; fitted_scene.toml holds the metaballs it started from)\n"
                                     + tomli_w.dumps(scene_t))
            paths.update(density=out / "fitted_density.npz", scene_texture=out / "fitted_scene_texture.toml")
        write_exr(out / "fit.exr", result.fit_image, result.fit_alpha)
        exp = auto_exposure(target.image)
        write_png_preview(out / "fit.png", result.fit_image, exp)
        write_png_preview(out / "target.png", target.image, exp)
        side_by_side(out / "side_by_side.png", target.image, result.fit_image, target.weight)
        paths.update(exr=out / "fit.exr", png=out / "fit.png", side_by_side=out / "side_by_side.png",
                     target_png=out / "target.png")
        # views=None (a caller that passes no views) writes the first view only, whatever view_images holds
        extra = zip((views or [])[1:], result.view_images[1:], strict=False)
        for i, ((vt, _), (vi, va)) in enumerate(extra, start=1):
            write_exr(out / f"fit_view{i}.exr", vi, va)
            side_by_side(out / f"side_by_side_view{i}.png", vt.image, vi, vt.weight)
            paths[f"exr_view{i}"] = out / f"fit_view{i}.exr"
            paths[f"side_by_side_view{i}"] = out / f"side_by_side_view{i}.png"
    convergence_plot(out / "convergence.png", result.history,
                     f"{result.solver}: {result.status.name}, final loss {result.loss:.3g}")
    paths["convergence"] = out / "convergence.png"
    rep = report_dict(result, target, options)
    with atomic_path(out / "report.json") as tmp:
        Path(tmp).write_text(json.dumps(rep, indent=1))
    paths["report"] = out / "report.json"
    remove_stale_outputs(out, paths.values())
    return paths


# every file name write_report may write: those this call did not write belong to an earlier fit
OUTPUT_PATTERNS = ("fitted_scene.toml", "fitted_scene_texture.toml", "fitted_density.npz",
                   "fit.exr", "fit.png", "target.png", "side_by_side.png", "convergence.png",
                   "report.json", "fit_view*.exr", "side_by_side_view*.png")


def remove_stale_outputs(out: Path, written) -> list:
    """Delete the outputs of an earlier fit into the same folder that this fit did not write (a fit
    that ends early, e.g. ``no_cloud``, must not leave the previous fit's scene and images beside
    its report). Only cloudfit's own output names are touched. Returns the removed paths."""
    import contextlib

    keep = {Path(p).resolve() for p in written}
    removed = []
    for pattern in OUTPUT_PATTERNS:
        for p in out.glob(pattern):
            if p.is_file() and p.resolve() not in keep:
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
                    removed.append(p)
    return removed
