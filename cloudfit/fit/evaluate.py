"""The fit's final evaluation (``cloudfit.fit.driver``): the fitted images' metrics, the uncertainties
at the optimum with the model check, and the voxel texture round for photos."""

from __future__ import annotations

import dataclasses

import torch

from cloudfit.fit.setup import model_check_name, model_check_settings
from cloudfit.fit.texture import texture_round
from cloudfit.fit.uncertainty import uncertainties
from forward.budget import MemoryBudgetError


def image_metrics(targets, images, info) -> tuple[dict, list]:
    """(metrics, per-view metrics) of fitted images [(image (H, W, 3), alpha)] against their targets:
    relative RMSE over the weighted pixels and over the weighted cloud pixels, SSIM over the image and
    the cloud. With several views the metrics are the worst view's and ``info["views"]`` lists each."""
    from cloudfit.fit.losses import relative_rmse, ssim_value

    per_view = []
    for vt, (vi, _) in zip(targets, images, strict=True):
        valid = vt.weight > 0
        per_view.append(dict(image_rel_rmse=relative_rmse(vi, vt.image, valid),
                             cloud_rel_rmse=relative_rmse(vi, vt.image, vt.cloud & valid),
                             ssim=ssim_value(vi, vt.image), cloud_ssim=ssim_value(vi, vt.image, vt.cloud)))
    metrics = dict(per_view[0])
    if len(targets) > 1:
        metrics.update(image_rel_rmse=max(m["image_rel_rmse"] for m in per_view),
                       cloud_rel_rmse=max(m["cloud_rel_rmse"] for m in per_view),
                       ssim=min(m["ssim"] for m in per_view), cloud_ssim=min(m["cloud_ssim"] for m in per_view))
        info["views"] = [dict(path=str(vt.path), **m) for vt, m in zip(targets, per_view, strict=True)]
    return metrics, per_view


def visibility_info(state, models, tau_max: float = 5.0, resolution: int = 32) -> dict:
    """How much of the fitted cloud the views see (``cloudfit.fit.visibility``): the fraction of its
    integrated extinction deeper than optical depth ``tau_max`` from every view's camera, in the fitted
    field voxelised at ``resolution`` voxels along its longest axis (at most the model's: a diagnostic,
    0.14 s per view at 32, 2.2 s at 64, one thread), with a statement when that part is large."""
    from cloudfit.fit.visibility import hidden_fraction, view_optical_depth

    if state is None or state.num_balls == 0:
        return {}
    with torch.no_grad():
        grid = models[0].density_grid(state, min(int(resolution), int(models[0].resolution)))
        ext = grid.values.detach().double() * float(state.extinction_scale)
        tau = view_optical_depth(ext, grid.spec, [m.camera for m in models])
    inside = ext > 0
    frac = hidden_fraction(ext, tau, tau_max)
    out: dict = dict(tau_max=float(tau_max), hidden_fraction=frac, views=len(models),
               max_view_optical_depth=float(tau[inside].max()) if bool(inside.any()) else 0.0)
    if frac >= 0.1:
        out["statement"] = (f"{frac:.0%} of the fitted cloud's extinction lies deeper than optical depth {tau_max:g} "
                            f"from every view: the images see it only through the diffuse light, and its density "
                            f"there is hardly determined by them (it follows the balls' shape fitted to the rest)")
    return out


def texture_stage(state, final_obj, targets, options, metrics, view_metrics, info, outdir, fp, resume):
    """The voxel texture round (``cloudfit.fit.texture``) after the fit: its images become the fit's
    images and metrics; the metaball model's metrics move to ``metrics["metaball"]``, the round's log to
    ``info["texture"]``. Returns (fit image, fit alpha, view images, density grid) of the textured cloud."""
    from cloudfit.fit.views import objective_views

    views = [(o.model, o.data, o.loss_fn) for o in objective_views(final_obj)]  # the final evaluation's models
    tex = texture_round(views, state, options, outdir=outdir, fingerprint=fp, resume=resume)
    new, new_views = image_metrics(targets, tex.images, info)  # all first: a failure leaves the metaball ones whole
    metrics["metaball"] = {k: metrics[k] for k in ("image_rel_rmse", "cloud_rel_rmse", "ssim", "cloud_ssim")}
    metrics.update(new)
    for m, n in zip(view_metrics, new_views, strict=True):
        m.update(n)
    info["texture"] = dict(tex.info, metaball_cloud_rel_rmse=metrics["metaball"]["cloud_rel_rmse"],
                           cloud_rel_rmse=metrics["cloud_rel_rmse"])
    return tex.images[0][0], tex.images[0][1], tex.images, tex.density


def final_uncertainties(final_obj, u_star, uncertainty_objective, final_settings, options, sky, set_settings,
                        info) -> dict:
    """The uncertainties at the optimum (``cloudfit.fit.uncertainty``): the Laplace posterior of
    ``uncertainty_objective()`` -> (objective, u) (the final objective, or with g free where g was
    held at its prior), its sigmas widened by the move to a finer model (``model_check_settings``:
    the fit's images rendered once more through it, ``final_obj`` at ``u_star``). ``set_settings``
    sets every view's render settings; they are ``final_settings`` again on return. Never raises:
    a failure is reported in ``["_meta"]["error"]``."""
    from cloudfit.fit.views import objective_views

    # the Jacobian by double-vjp JVPs is exact only to the tolerance of the iterative solves inside
    # the model (the ordinates' GMRES at 1e-3 gave <v, J t> vs <J^T v, t> 2e-4 apart, and central
    # differences of a solve at that tolerance are worse): solve tightly for these few columns
    tight = dataclasses.replace(final_settings, ordinates_tol=min(final_settings.ordinates_tol,
                                                                  options.uncertainty_ordinates_tol))
    set_settings(tight)
    try:
        check = model_check_settings(final_settings, options, sky)
        check_images, check_error = None, None
        if check is not None:  # the same optimum through a finer model, once per view
            set_settings(check)
            try:
                with torch.no_grad():
                    check_images = [vobj.image(u_star)[0] for vobj in objective_views(final_obj)]
            except (MemoryError, MemoryBudgetError, RuntimeError) as exc:  # the finer grid out of memory
                if isinstance(exc, RuntimeError) and not isinstance(exc, torch.OutOfMemoryError) and \
                        "allocate" not in str(exc):
                    raise
                check_error, check = f"model check skipped: {type(exc).__name__}: {exc}", None
            set_settings(tight)
        unc_obj, unc_u = uncertainty_objective()
        unc = uncertainties(unc_obj, unc_u, options.uncertainty_params, options.noise_block_px, check_images,
                            model_check_name(check) if check is not None else "")
        if check_error is not None:
            unc.setdefault("_meta", {})["model_check"] = dict(error=check_error)
        if info.get("g_hold", {}).get("held") and "g" in unc.get("_meta", {}).get("determination", {}):
            det = unc["_meta"]["determination"]["g"]
            det["held"] = True
            g_end = info["g_hold"].get("g_at_end_of_free_stage", float("nan"))
            where = ("at the last stage's start" if info["g_hold"].get("decided_at") == "start" else
                     f"where a pass with g free ended, at g = {g_end:.3f}")
            det["statement"] = (f"not determined by the image (information fraction "
                                f"{info['g_hold']['information_fraction']:.2f} {where}): held at the prior's mean; "
                                f"the sigma is the prior's, narrowed by what the image says")
    except Exception as exc:  # report, never crash at the end of a fit
        unc = {"_meta": dict(error=f"{type(exc).__name__}: {exc}")}
    finally:
        set_settings(final_settings)
    return unc
