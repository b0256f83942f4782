"""The fitting loop: ``fit`` (stages, checkpoints, the g hold, uncertainties; see ``cloudfit.fit``). The
model and state builders are in ``cloudfit.fit.setup``, grow / prune in ``cloudfit.fit.structure``."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from pathlib import Path

import numpy as np
import torch

from cloudfit.fit.evaluate import final_uncertainties, image_metrics, texture_stage, visibility_info
from cloudfit.fit.g_hold import GHold
from cloudfit.fit.options import FitOptions
from cloudfit.fit.result import FitResult, FitStatus
from cloudfit.fit.setup import (
    _exposure_init,
    build_model,
    final_render_settings,
    fit_render_settings,
    initial_state,
    level_resolution,
    photo_camera,
    pinned_auto_settings,
)
from cloudfit.fit.structure import detail_round, prune_unseen, seen_by_loss, structure_round
from cloudfit.fit.targets import Target
from cloudfit.fit.torch_solvers import make_solver

__all__ = ["fit", "build_model", "initial_state", "structure_round", "level_resolution", "photo_camera",
           "fit_render_settings", "final_render_settings"]


# ---------------------------------------------------------------------------------------------
# the fit loop
# ---------------------------------------------------------------------------------------------

class _Progress:
    def __init__(self, total, enabled):
        from cloudfit.logs import progress_bar

        self.bar = progress_bar(total, "fit", "it", enabled=enabled)

    def update(self, n, **post):
        self.bar.update(n)
        self.bar.set_postfix(post, refresh=False)

    def skip_to(self, n):
        if n > self.bar.n:
            self.bar.update(n - self.bar.n)

    def close(self):
        self.bar.close()


def fit(target: Target | list, options: FitOptions | None = None, outdir: str | Path | None = None, resume: bool = False,
        progress: bool = True, stop_after: int | None = None, write_outputs: bool = True) -> FitResult:
    """Fit the target (or a list of targets: several views of one cloud, ``cloudfit.fit.views``);
    see the module docstring. ``stop_after`` (tests) simulates a kill after that many iterations
    (after the checkpoint is written). With ``outdir``, checkpoints go there and, with
    ``write_outputs``, the report files at the end. Balls start from view 0's cloud mask; grow and
    prune look at view 0 and test removals on every view's loss.

    The transport solves inside the renders start from the previous render's solution
    (``forward.krylov.warm_starts``), forgotten at every checkpoint (written or not), so that a
    resumed fit repeats the uninterrupted one exactly."""
    from forward.krylov import warm_starts

    with warm_starts():
        return _fit(target, options, outdir, resume, progress, stop_after, write_outputs)


def _fit(target: Target | list, options: FitOptions | None, outdir: str | Path | None, resume: bool, progress: bool,
         stop_after: int | None, write_outputs: bool) -> FitResult:
    from cloudfit.fit.checkpoint import CHECKPOINT_NAME, fingerprint, load_checkpoint, save_checkpoint
    from cloudfit.fit.losses import Objective, build_levels, relative_rmse
    from cloudfit.fit.params import CloudState, FitParameters
    from cloudfit.fit.priors import Prior, build_priors, stage_prior_weight
    from cloudfit.fit.views import MultiViewObjective

    targets = list(target) if isinstance(target, (list, tuple)) else [target]
    if not targets:
        raise ValueError("fit needs a target")
    target = targets[0]
    options = options or FitOptions()
    torch.manual_seed(options.seed)
    t0 = time.perf_counter()
    outdir = Path(outdir) if outdir is not None else None
    ckpt_path = outdir / CHECKPOINT_NAME if outdir is not None else None
    fp = fingerprint(target.image, options.to_dict(), dict(kind=target.kind, path=str(target.path)))
    if len(targets) > 1:
        fp = fingerprint(np.concatenate([t.image.reshape(-1) for t in targets]), options.to_dict(),
                         dict(kind=target.kind, paths=[str(t.path) for t in targets]))

    if not target.has_cloud:
        res = FitResult(FitStatus.no_cloud, f"{FitStatus.no_cloud.message} ({int(target.cloud.sum())} cloud pixels "
                        f"in {target.width}x{target.height}; mask: {target.info.get('mask', {}).get('method', '?')})",
                        options.solver, info=dict(target=target.info))
        if outdir is not None and write_outputs:
            from cloudfit.fit.report import write_report

            write_report(res, target, options, outdir, None)
        return res

    model, base, free = build_model(target, options)
    models = [model] + [build_model(t, options)[0] for t in targets[1:]]
    levels_views = [build_levels(t.image, t.weight, t.cloud, options.levels, model.dtype, options.loss_mask)
                    for t in targets]
    levels_data = levels_views[0]
    n_stages = options.levels + 1
    full_res = model.resolution
    coarse_settings = model.settings
    final_settings = final_render_settings(coarse_settings, options, len(targets))

    def stage_level(s):
        return options.levels - s

    def stage_resolution(s):
        return level_resolution(full_res, stage_level(s))

    def objective_for(state, params, stage, u_prior=None, prior_weight=0.0):
        views = [Objective(m, params, state, lv[stage_level(stage)], options.loss, stage_resolution(stage),
                           options.reg_weight if i == 0 else 0.0, u_prior if i == 0 else None, options.log_eps,
                           priors=priors if i == 0 else None, prior_weight=prior_weight if i == 0 else 0.0)
                 for i, (m, lv) in enumerate(zip(models, levels_views, strict=True))]
        return views[0] if len(views) == 1 else MultiViewObjective(views)

    def set_settings(settings):
        for m in models:
            m.settings = settings

    def stage_free(stage):
        """The free groups of a stage: g and albedo only at full size unless optics_in_coarse_stages."""
        if options.optics_in_coarse_stages or stage == n_stages - 1:
            return free
        held = tuple(g for g in free if g not in ("g", "albedo"))
        return held or free

    elevation_min = 0.5 if (options.priors and options.sun_above_horizon and "sun" in free) else -89.5
    param_kw = dict(albedo_min=options.albedo_min, elevation_min=elevation_min)
    priors: list = []

    def fresh_start(scale: float):
        """The initial state (from the target alone, deterministic), its balls' densities x ``scale``."""
        st, discs_, init_info_ = initial_state(target, model, base, options, list(zip(targets, models, strict=True)))
        st = dataclasses.replace(st, densities=st.densities * float(scale))
        st = _exposure_init(st, model, target, levels_data, free)
        if elevation_min > -89.5:  # the sun above the horizon: start inside the bound
            st = dataclasses.replace(st, sun_elevation_deg=st.sun_elevation_deg.clamp(1.0, 89.0))
        return st, discs_, init_info_

    history: list = []
    structure: list = []
    elapsed_before = 0.0
    start_stage, start_iter = 0, 0
    ck = None
    if outdir is not None and outdir.is_dir():  # temporary checkpoints of a fit killed mid-write are ours
        for stale in outdir.glob(f".{CHECKPOINT_NAME}.*"):
            with contextlib.suppress(FileNotFoundError):
                stale.unlink()
    info: dict = dict(target=target.info, free=list(free))
    if resume and ckpt_path is not None and ckpt_path.is_file():
        ck = load_checkpoint(ckpt_path, fp)
        state = CloudState.from_json(ck["state"])
        history, structure = ck["history"], ck["structure"]
        elapsed_before = ck["elapsed"]
        start_stage, start_iter = ck["stage"], ck["iteration"]
        info.update(ck["info"])
        priors = [Prior(**p) for p in info.get("priors", [])]
        info["resumed_from"] = dict(stage=start_stage, iteration=start_iter, elapsed_s=elapsed_before)
    else:
        state, discs, init_info = fresh_start(options.init_thickness_starts[0])
        priors = build_priors(options, free, state, target.kind)
        init_info["priors"] = [p.to_json() for p in priors]
        info.update(init_info)
        structure.append(dict(stage=-1, action="init", balls=state.num_balls,
                              criterion=("sphere packing of the views' visual hull" if "balls" in init_info.get("hull", {})
                                         else "disc packing of the cloud mask's distance transform")
                              + f" to {options.init_coverage:.0%} coverage"))
        if state.num_balls == 0:
            res = FitResult(FitStatus.no_cloud, FitStatus.no_cloud.message + " (no disc of the minimum radius fits)",
                            options.solver, info=info)
            return res

    g_hold = GHold(options, priors, info, structure, objective_for, models, param_kw, n_stages - 1)
    total_iters = sum(options.iters)
    bar = _Progress(total_iters, progress)
    bar.skip_to(len(history))
    status = FitStatus.max_iterations
    message = ""
    solver_message = ""
    global_it = len(history)
    total_evals = int(ck.get("evaluations", 0)) if ck is not None else 0
    last_objective = None
    last_u = None
    params = None
    stop = False
    time_limit = options.time_limit_s or None  # 0 = no limit
    n_detail = options.detail_balls_for(target.kind)  # the fractal-detail round after the full-size stage

    def elapsed():
        return elapsed_before + time.perf_counter() - t0

    def checkpoint(stage, it, st, params_, solver_, u_prior_, stage_loss0_, prior_weight_=0.0):
        from forward.krylov import clear_warm_starts

        clear_warm_starts()  # a fit resumed from here starts its solves cold, so this one does too
        if ckpt_path is None:
            return
        save_checkpoint(ckpt_path, dict(
            fingerprint=fp, stage=stage, iteration=it, state=st.to_json(),
            params=None if params_ is None else params_.to_json(),
            solver=None if solver_ is None else solver_.state_dict(),
            u_prior=None if u_prior_ is None else u_prior_.clone(), stage_loss0=stage_loss0_, prior_weight=prior_weight_,
            history=history, structure=structure, elapsed=elapsed(), info=info, evaluations=total_evals))

    def image_loss(st, stage, with_rmse: bool = False):
        """The image part of the stage's loss at st (all views), for comparing starts; with
        ``with_rmse`` also (at full size) view 0's cloud relative RMSE: (loss, rmse)."""
        from cloudfit.fit.views import objective_views

        prm = FitParameters.for_state(stage_free(stage), st, **param_kw)
        loss, rmse = 0.0, None
        with torch.no_grad():
            for i, v in enumerate(objective_views(objective_for(st, prm, stage))):
                img = v.image(prm.pack(st))[0]
                loss += float(v.loss_fn.total(img))
                if with_rmse and i == 0 and stage_level(stage) == 0:
                    rmse = relative_rmse(img.double().numpy(), target.image, target.cloud & (target.weight > 0))
        return (loss, rmse) if with_rmse else loss

    def thickness_starts(main_state, n_iters):
        """One view of a thick cloud has a thin-cloud local minimum (backlit, bright sky): run the
        first stage from each other start of ``init_thickness_starts`` as the main run ran it and
        continue from the start whose image loss is lowest (``info["thickness_starts"]``)."""
        nonlocal total_evals
        trials = [dict(scale=options.init_thickness_starts[0], image_loss=image_loss(main_state, 0))]
        states = [main_state]
        stage_s = elapsed()
        for scale in options.init_thickness_starts[1:]:
            if time_limit is not None and elapsed() + stage_s > time_limit:
                trials.append(dict(scale=scale, image_loss=None, skipped="time limit"))
                continue
            st, _, _ = fresh_start(scale)
            prm = FitParameters.for_state(stage_free(0), st, **param_kw)
            u0 = prm.pack(st)
            obj = objective_for(st, prm, 0, u0)
            if priors:
                obj.with_prior_weight(stage_prior_weight(obj, u0, options.noise_block_px)["variance"])
            slv = make_solver(options.stage_solver(False), obj, u0, options, n_iters)
            finite = True
            for _ in range(n_iters):
                loss_, conv_ = slv.step()
                if not math.isfinite(loss_):
                    finite = False
                    break
                if conv_:
                    break
            total_evals += obj.evaluations
            if not finite:
                trials.append(dict(scale=scale, image_loss=None, skipped="not finite"))
                continue
            st = prm.unpack(slv.u.detach().clone(), st).detach()
            trials.append(dict(scale=scale, image_loss=image_loss(st, 0)))
            states.append(st)
        ok = [t for t in trials if t["image_loss"] is not None]  # one per entry of states
        best = min(range(len(ok)), key=lambda i: ok[i]["image_loss"])
        info["thickness_starts"] = dict(trials=trials, chosen=ok[best]["scale"])
        structure.append(dict(stage=0, action="thickness start", balls=states[best].num_balls,
                              criterion=f"densities x {ok[best]['scale']:g} at the start: the lowest first-stage "
                                        f"image loss of {[t['scale'] for t in trials]}"))
        return states[best]

    def final_round(st, stopped: bool = False) -> bool:
        """After a pass of the last stage (``final_structure_rounds``, ``detail_balls``): keep the pass
        with the lowest image loss so far, then, while rounds are left and the time limit leaves room
        for the round and one more pass, a prune/grow round at full size, and after those the fractal
        detail round (``structure.detail_round``, once). True, with ``state`` replaced, where the
        round changed the balls (the last stage is then run again from them). When no round follows
        (or ``stopped``: the time limit ended the pass), ``state`` becomes the best pass's (a round
        whose balls did not pay is undone). What was done is in ``info["final_structure_rounds"]``,
        so in the checkpoint and the report."""
        nonlocal state
        last = n_stages - 1
        rec = info.setdefault("final_structure_rounds", dict(done=0, passes=[]))
        loss_now, rmse_now = image_loss(st, last, with_rmse=True)
        rec["passes"].append(dict(balls=st.num_balls, image_loss=loss_now, cloud_rel_rmse=rmse_now))
        best = rec.get("best")
        if best is None or loss_now < best["image_loss"]:
            best = rec["best"] = dict(image_loss=loss_now, pass_index=len(rec["passes"]) - 1, state=st.to_json())

        def keep_best(why: str) -> bool:
            nonlocal state, last_objective, last_u
            if best["pass_index"] != len(rec["passes"]) - 1:
                state = CloudState.from_json(best["state"])
                last_objective, last_u = None, None  # the final evaluation starts from this state
                structure.append(dict(stage=last, action="kept an earlier pass", balls=state.num_balls,
                                      criterion=f"pass {best['pass_index']} of the full-size stage had the lowest image "
                                                f"loss ({best['image_loss']:.4g} against {loss_now:.4g} now); {why}"))
            return False

        if stopped:
            return keep_best("the time limit ended the last pass")
        pass_s = elapsed() - stage_t0
        if rec["done"] >= options.final_structure_rounds or not (options.prune or options.grow):
            if n_detail <= 0 or "detail" in rec:
                return keep_best("no rounds left")
            if time_limit is not None and elapsed() + 1.5 * pass_s > time_limit:
                rec["detail"] = dict(skipped="the time limit would be passed")
                return keep_best("no room for the detail round: the time limit would be passed")
            state, added = detail_round(st, options, n_detail, structure, last, options.seed,
                                        seen_by_loss(list(zip(models, targets, strict=True))))
            rec["detail"] = dict(added=added, after_pass=len(rec["passes"]) - 1)
            if not added:
                return keep_best("the detail round added no ball")
            checkpoint(last, 0, state, None, None, None, None)
            return True
        if time_limit is not None and elapsed() + 1.5 * pass_s > time_limit:
            rec["skipped"] = "the time limit would be passed"
            return keep_best(rec["skipped"])
        n_log = len(structure)
        level = stage_level(last)
        t_round = elapsed()
        new_state = structure_round(st, model, levels_data[level],
                                    lambda s: objective_for(s, FitParameters.for_state(stage_free(last), s, **param_kw), last),
                                    options, target, structure, last,
                                    [(m, lv[level], t) for m, lv, t in zip(models, levels_views, targets, strict=True)],
                                    density_scale=float(info.get("thickness_starts", {}).get(
                                        "chosen", options.init_thickness_starts[0])), base_loss=loss_now)
        rec["done"] += 1
        if not any(e.get("action") in ("prune", "grow") for e in structure[n_log:]):
            return keep_best("the round changed no ball")
        if time_limit is not None and elapsed() + pass_s > time_limit:  # the round itself took the room
            rec["skipped"] = f"the time limit would be passed (the round took {elapsed() - t_round:.0f} s)"
            return keep_best(rec["skipped"])
        state = new_state
        checkpoint(last, 0, state, None, None, None, None)
        return True

    try:
        stage = start_stage
        while stage < n_stages:
            stage_start_state, stage_t0 = state, elapsed()
            if stage == n_stages - 1:
                final_settings = pinned_auto_settings(final_settings, model, state, target.width, target.height, full_res,
                                                      info)
            set_settings(final_settings if stage == n_stages - 1 else coarse_settings)
            level = stage_level(stage)
            n_iters = options.iters[stage]
            resuming_here = ck is not None and stage == start_stage and ck.get("solver") is not None
            if resuming_here:
                assert ck is not None
                params = FitParameters.from_json(ck["params"])
                u_prior = ck["u_prior"]
                stage_loss0 = ck["stage_loss0"]
                prior_weight = float(ck.get("prior_weight", 0.0))
                objective = objective_for(state, params, stage, u_prior, prior_weight)
            else:
                stage_groups = stage_free(stage)
                if stage == n_stages - 1 and "g" in stage_groups and g_hold.undetermined_at_start(state, stage_groups, stage):
                    stage_groups = tuple(g for g in stage_groups if g != "g")
                params = FitParameters.for_state(stage_groups, state, **param_kw)
                u_prior = params.pack(state)
                stage_loss0 = None
                objective = objective_for(state, params, stage, u_prior)
                prior_weight = 0.0
                if priors:  # the image residuals' own noise weighs the priors (cloudfit.fit.priors)
                    est = stage_prior_weight(objective, u_prior, options.noise_block_px)
                    prior_weight = est["variance"]
                    objective.with_prior_weight(prior_weight)
                    info.setdefault("prior_weights", []).append(dict(stage=stage, weight=prior_weight,
                                                                     inflation=est["inflation"]))
            name = options.stage_solver(stage == n_stages - 1)
            solver = make_solver(name, objective, u_prior, options, n_iters)
            it0 = 0
            if resuming_here:
                assert ck is not None
                solver.load_state_dict(ck["solver"])
                it0 = start_iter
            last_objective = (objective, stage, solver)
            last_now = elapsed()
            converged = False
            for it in range(it0, n_iters):
                loss, conv = solver.step()
                global_it += 1
                now = elapsed()
                if not math.isfinite(loss):
                    status = FitStatus.nan
                    message = f"{status.message} (stage {stage}, level {level}, iteration {it + 1})"
                    if solver.message.startswith("solver error"):
                        status = FitStatus.solver_error
                        message = f"{status.message}: {solver.message}"
                    stop = True
                    solver.u = solver.last_finite_u
                    break
                if stage_loss0 is None:
                    stage_loss0 = loss
                history.append(dict(iteration=global_it, time_s=now, loss=loss, stage=stage, level=level,
                                    balls=state.num_balls, evaluations=objective.evaluations))
                bar.update(1, loss=f"{loss:.3e}", stage=stage, balls=state.num_balls)
                if loss > options.divergence_factor * stage_loss0:
                    status = FitStatus.diverged
                    message = (f"{status.message} (loss {loss:.3g} > {options.divergence_factor:g} x {stage_loss0:.3g}, "
                               f"stage {stage}, iteration {it + 1})")
                    solver.u = solver.last_finite_u
                    stop = True
                    break
                if conv:
                    converged = True
                    solver_message = solver.message
                    break
                step_dt = now - last_now
                last_now = now
                # stop when the limit is passed, or would be passed by one more iteration like this one
                if time_limit is not None and (now > time_limit or now + step_dt > time_limit):
                    status = FitStatus.time_limit
                    message = (f"{status.message} ({now:.1f} s elapsed, limit {time_limit:g} s would be passed by the "
                               f"next iteration; stage {stage}, iteration {it + 1})")
                    stop = True
                    break
                if options.checkpoint_every and (it + 1) % options.checkpoint_every == 0 and it + 1 < n_iters:
                    checkpoint(stage, it + 1, state, params, solver, u_prior, stage_loss0, prior_weight)
                    if stop_after is not None and global_it >= stop_after:
                        bar.close()
                        return FitResult(FitStatus.time_limit, f"killed after {global_it} iterations (test)",
                                         options.solver, history=history, info=info)
            solver_message = solver.message
            if getattr(solver, "fallback", None):
                info.setdefault("solver_fallbacks", []).append(dict(stage=stage, reason=solver.fallback))
                solver_message = f"{solver.fallback.split(':')[0]} (forward mode unavailable, see info); {solver.message}"
            total_evals += objective.evaluations
            u_final = solver.u.detach().clone()
            state = params.unpack(u_final, state).detach()
            last_u = u_final
            if stop:
                if (stage == n_stages - 1 and status == FitStatus.time_limit
                        and "best" in info.get("final_structure_rounds", {})):
                    final_round(state, stopped=True)  # a later pass cut short: the best pass is the result
                break
            if stage == n_stages - 1 and "g" in params.free and g_hold.left_to_prior_at_end(objective, u_final, state.num_balls):
                # the image does not determine the g this stage ended at: the stage again from its start,
                # g held at the prior's mean (at most once: g is then not free)
                if time_limit is None or elapsed() + (elapsed() - stage_t0) <= time_limit:
                    state = stage_start_state
                    last_objective = None
                    checkpoint(stage, 0, state, None, None, None, None)
                    continue
                info["g_hold"].update(held=False, value=info["g_hold"]["g_at_end_of_free_stage"],
                                      rerun="skipped: the time limit would be passed")
            if (stage == n_stages - 1 and ((options.final_structure_rounds > 0 and (options.prune or options.grow))
                                           or n_detail > 0)
                    and final_round(state)):
                continue  # the full-size stage again, from the new balls
            if converged and stage == n_stages - 1:
                status = FitStatus.converged
            if stage == 0 and n_stages > 1 and len(options.init_thickness_starts) > 1:
                state = thickness_starts(state, n_iters)
            if stage < n_stages - 1:
                if options.prune or options.grow:
                    state = structure_round(state, model, levels_data[level],
                                            lambda s, st=stage: objective_for(
                                                s, FitParameters.for_state(free, s, **param_kw), st),
                                            options, target, structure, stage,
                                            [(m, lv[level], t) for m, lv, t in zip(models, levels_views, targets, strict=True)],
                                            density_scale=float(info.get("thickness_starts", {}).get(
                                                "chosen", options.init_thickness_starts[0])))
                checkpoint(stage + 1, 0, state, None, None, None, None)
                if stop_after is not None and global_it >= stop_after:
                    bar.close()
                    return FitResult(FitStatus.time_limit, f"killed after {global_it} iterations (test)",
                                     options.solver, history=history, info=info)
            stage += 1
    finally:
        bar.close()

    if status == FitStatus.max_iterations and converged:
        status = FitStatus.converged
    if not message:
        message = status.message

    if "best" in info.get("final_structure_rounds", {}):
        info["final_structure_rounds"]["best"].pop("state", None)  # the state is the result's
    if options.prune and status.ok and state is not None and state.num_balls > 1:
        last = n_stages - 1
        pruned = prune_unseen(state, lambda s: objective_for(s, FitParameters.for_state(stage_free(last), s, **param_kw), last),
                              seen_by_loss(list(zip(models, targets, strict=True))), options, structure, last)
        if pruned.num_balls != state.num_balls:
            state, last_objective, last_u = pruned, None, None  # the final evaluation starts from this state
    # final evaluation at full size and full grid
    final_settings = pinned_auto_settings(final_settings, model, state, target.width, target.height, full_res, info)
    set_settings(final_settings)
    ordinates = final_settings.multiple_scattering == "discrete_ordinates"
    info["final_model"] = dict(multiple_scattering=final_settings.multiple_scattering,
                               ordinates_n=int(final_settings.ordinates_n) if ordinates else None,
                               ordinates_interpolation=final_settings.ordinates_interpolation if ordinates else None,
                               ms_downsample=int(final_settings.ms_downsample),
                               sky_elements=int(final_settings.sky_elements))
    if last_objective is not None and last_objective[1] == n_stages - 1 and last_u is not None:
        final_obj = last_objective[0]
        final_params, u_star = final_obj.params, last_u
    else:
        final_params = FitParameters.for_state(free, state, **param_kw)
        final_obj = objective_for(state, final_params, n_stages - 1, None,
                                  float(info.get("prior_weights", [{}])[-1].get("weight", 0.0)))
        u_star = final_params.pack(state)
    from cloudfit.fit.views import objective_views

    view_images, final_loss = [], 0.0
    with torch.no_grad():
        for vobj in objective_views(final_obj):
            img, alpha = vobj.image(u_star)
            final_loss += float(vobj.loss_fn.total(img))
            view_images.append((img.double().numpy(), alpha.double().numpy()))
    fit_img, fit_alpha = view_images[0]
    valid = target.weight > 0
    metrics, view_metrics = image_metrics(targets, view_images, info)  # multi-view: the worst view's, and each
    try:  # a diagnostic: never let it end a finished fit
        info["visibility"] = visibility_info(state, models)
    except (RuntimeError, ValueError, MemoryError) as exc:
        info["visibility"] = dict(error=f"{type(exc).__name__}: {exc}")
    if (status.ok and options.poor_fit_rmse > 0 and math.isfinite(metrics["cloud_rel_rmse"])
            and metrics["cloud_rel_rmse"] > options.poor_fit_rmse):
        message = (f"{FitStatus.poor_fit.message} (cloud relative RMSE {metrics['cloud_rel_rmse']:.0%}"
                   f"{' (worst view)' if len(targets) > 1 else ''} > "
                   f"poor_fit_rmse {options.poor_fit_rmse:.0%} on {int((target.cloud & valid).sum())} cloud pixels; "
                   f"the fit itself ended as: {message})")
        status = FitStatus.poor_fit
    unc = {}
    if options.uncertainty and math.isfinite(final_loss):

        def uncertainty_objective():  # g held at its prior: its posterior there, with the prior
            if "g" in free and "g" not in final_params.free:
                params_g = FitParameters.for_state(tuple(final_params.free) + ("g",), state, **param_kw)
                return objective_for(state, params_g, n_stages - 1, None,
                                     float(info.get("prior_weights", [{}])[-1].get("weight", 0.0))), params_g.pack(state)
            return final_obj, u_star

        unc = final_uncertainties(final_obj, u_star, uncertainty_objective, final_settings, options, model.sky,
                                  set_settings, info)
    n_texture, texture_density = options.texture_iters_for(target.kind), None
    if n_texture > 0 and status.ok and state is not None and state.num_balls > 0:
        try:
            fit_img, fit_alpha, view_images, texture_density = texture_stage(
                state, final_obj, targets, options.replace(texture_iters=n_texture), metrics, view_metrics, info,
                outdir, fp, resume)
        except Exception as exc:  # report, never crash at the end of a fit: the metaball model's image stands
            info["texture"] = dict(error=f"{type(exc).__name__}: {exc}",
                                   note="the voxel texture round failed: the image and metrics are the metaball model's")
    if target.truth is not None:
        metrics["g_error"] = float(state.g) - target.truth["g"]
        metrics["albedo_error"] = float(state.albedo) - target.truth["albedo"]
        metrics["true_balls"] = target.truth["n_balls"]
    info["timings"] = dict(fit_s=elapsed())
    solver_names = options.solver if options.stage_solver(True) == options.solver else \
        f"{options.solver}+{options.stage_solver(True)}"
    res = FitResult(status, message, solver_names, loss=final_loss, time_s=elapsed(), iterations=len(history),
                    evaluations=total_evals, state=state, params=final_params, history=history,
                    structure=structure, uncertainty=unc, metrics=metrics, solver_message=solver_message,
                    fit_image=fit_img, fit_alpha=fit_alpha, info=info, view_images=view_images,
                    texture_density=texture_density)
    if outdir is not None and write_outputs:
        from cloudfit.fit.report import write_report

        res.info["outputs"] = str(outdir)
        write_report(res, target, options, outdir, model, views=list(zip(targets, models, strict=True)))
    if ckpt_path is not None:
        from cloudfit.fit.checkpoint import remove_checkpoint

        remove_checkpoint(ckpt_path)  # the fit is complete: a later --resume starts afresh
    return res
