"""Model selection between a fit's stages: prune the balls the image does not need, grow new ones
on the under-covered or badly fitted cloud pixels (see ``cloudfit.fit``); after the full-size stage,
grow fractal detail on the fitted cloud's surface (``detail_round``)."""

from __future__ import annotations

import numpy as np
import torch

from cloudfit.fit.options import FitOptions
from cloudfit.fit.setup import level_resolution
from cloudfit.fit.targets import Target

__all__ = ["structure_round", "detail_round", "seen_by_loss", "prune_unseen"]


def _image_loss(objective_factory, state) -> float:
    """The image part of the loss at ``state`` (all views) of the objective ``objective_factory`` builds."""
    obj = objective_factory(state)
    return obj.image_only_loss(obj.params.pack(state))


def _without(state, drop):
    """``state`` without the balls whose indices are in ``drop``."""
    gone = set(drop)
    keep = [i for i in range(state.num_balls) if i not in gone]
    return state.with_balls(state.centres[keep], state.radii[keep], state.densities[keep])


def _camera_float64(model, width: int, height: int):
    """The model's camera for a (width, height) image with its vectors in float64."""
    cam = model.camera_for(width, height)
    return type(cam)(*(x.double() for x in (cam.position, cam.look_at, cam.up)), cam.fov_y_deg, cam.width, cam.height)


def structure_round(state, model, data, objective_factory, options: FitOptions, target: Target, log: list,
                    stage: int, views: list | None = None, density_scale: float = 1.0, base_loss: float | None = None):
    """Prune balls whose removal raises the loss by less than ``prune_tol`` (relative; at most a
    quarter of the balls per round, the least useful first, never the last ball), then grow up to
    ``grow_max`` balls on the under-covered cloud pixels (target cloud mask where the fit's alpha is
    below 0.5, or below half the target's alpha where it is known) and on the high-residual cloud
    pixels (3x3-mean |luminance error| > ``grow_residual`` x the median cloud luminance), by the same
    disc packing as the initialisation, at the median depth of the existing balls; a grown ball
    must then earn its place at the next prune test. Several views (``views``: [(model, data,
    target)], view 0 first): the prune test uses every view's loss (``objective_factory``), and
    balls grow on the worst-fitted view's pixels first (largest loss), then on the next
    view's, until ``grow_max``."""

    if base_loss is None:  # the caller may know it: the image loss of ``state`` (all views)
        base_loss = _image_loss(objective_factory, state)
    B = state.num_balls
    if options.prune and B > 1:
        incs = [(_image_loss(objective_factory, _without(state, [b])) - base_loss) / max(base_loss, 1e-30)
                for b in range(B)]
        ranked = np.argsort(incs)
        log.append(dict(stage=stage, action="prune-test", balls=B,
                        smallest_increases=[round(float(incs[int(b)]), 6) for b in ranked[:6]]))
        drop = [int(b) for b in ranked[: max(1, B // 4)] if incs[int(b)] < options.prune_tol][: B - 1]
        if drop:
            state = _without(state, drop)
            log.append(dict(stage=stage, action="prune", balls=sorted(drop), loss_increase=[float(incs[b]) for b in sorted(drop)],
                            criterion=f"relative loss increase < {options.prune_tol}", now=state.num_balls))
    budget = options.grow_max
    views = views or [(model, data, target)]
    order = list(range(len(views)))
    if len(views) > 1 and options.grow:  # the worst-fitted view grows first
        from cloudfit.fit.views import objective_views

        obj = objective_factory(state)
        u0 = obj.params.pack(state)
        view_loss = [v.image_only_loss(u0) for v in objective_views(obj)]
        order = sorted(order, key=lambda i: -view_loss[i])
    max_balls = options.max_balls_for(target.kind)
    for vi in order:
        v_model, v_data, v_target = views[vi]
        if not (options.grow and budget > 0 and state.num_balls < max_balls):
            break
        n_new = min(budget, max_balls - state.num_balls)
        state, discs = _grow_on_view(state, v_model, v_data, v_target, n_new, options, density_scale)
        budget -= len(discs)
        if discs:
            log.append(dict(stage=stage, action="grow", added=len(discs), view=vi,
                            discs_px=[[round(v, 2) for v in x] for x in discs],
                            criterion=f"disc radius >= {options.grow_min_px} px in the under-covered or "
                                      f"high-residual (> {options.grow_residual:g} x median cloud luminance) pixels",
                            now=state.num_balls))
    return state


def _grow_on_view(state, model, data, target, n_new: int, options: FitOptions, density_scale: float = 1.0):
    """Up to ``n_new`` balls on one view's under-covered or high-residual cloud pixels (see
    ``structure_round``), at the median depth of the existing balls along that view, their
    densities from the target's alpha as for the initial balls, x ``density_scale`` (the fit's
    chosen thickness start). Returns (state, discs)."""
    from cloudfit.fit.init import balls_from_discs, pack_discs

    with torch.no_grad():
        img, alpha, _ = model.render(state, data.width, data.height, data.level,
                                     level_resolution(model.resolution, data.level))
    a = alpha.double().numpy()
    cloud = data.cloud.numpy()
    if target.alpha is not None and data.level == 0:
        under = cloud & (a < 0.5 * target.alpha)
    else:
        under = cloud & (a < 0.5)
    if options.grow_residual > 0:
        from scipy import ndimage

        from cloudfit.fit.targets import luminance

        lt = luminance(data.image.double().numpy())
        lf = luminance(img.double().numpy())
        err = ndimage.uniform_filter(np.abs(lf - lt), 3)
        ref = max(float(np.median(lt[cloud])) if cloud.any() else float(lt.mean()), 1e-12)
        under = under | (cloud & (err > options.grow_residual * ref))
    discs = pack_discs(under, n_new, 1.0, options.grow_min_px)
    if not discs:
        return state, discs
    cam = _camera_float64(model, data.width, data.height)
    fwd = cam.basis()[2]
    depths = ((state.centres - cam.position) @ fwd) if state.num_balls else torch.tensor([5.0])
    depth = float(depths.median())
    talpha = None
    if target.alpha is not None:
        f = target.width // data.width
        talpha = target.alpha[::f, ::f][: data.height, : data.width]
    c, r, d = balls_from_discs(discs, cam, depth, float(state.extinction_scale), talpha)
    d = d * float(density_scale)
    state = state.with_balls(torch.cat([state.centres, c]), torch.cat([state.radii, r]),
                             torch.cat([state.densities, d]))
    return state, discs


def detail_round(state, options: FitOptions, n: int, log: list, stage: int, seed: int, allowed=None):
    """Fractal detail on the fitted surface: ``n`` child balls (``options.detail_balls_for``) grown by the paper's
    process (``cloudfit.modelling.grow``, one level) on the isosurface of the fitted balls, to be
    fitted with them in the next pass of the full-size stage.

    The surface is the field's level ``0.1 x`` the balls' mean density (where a lone ball of that
    density ends); children are seeded uniformly by area (no upward bias, no flat base: the fit's
    frame need not have z up), their radii ``detail_radius_ratio x`` the balls' mean radius (jitter
    +-30 %), centres on the surface (moved along the outward normal by -0.125..+0.375 radii),
    densities ``detail_density_ratio x`` the mean density. ``allowed``: callable((K, 3) float64
    centres) -> (K,) bool, the children the images constrain (``seen_by_loss``); twice the number
    is grown and the first allowed ones are kept, so no child hangs where no loss sees it (on a
    photo's ignored ground). Deterministic in ``seed``. Returns (state, added)."""
    from cloudfit.modelling import GrowthConfig, Metaballs, grow

    n = int(n)
    B = state.num_balls
    if n <= 0 or B == 0:
        return state, 0
    c, r, d = (x.detach().double().cpu().numpy() for x in (state.centres, state.radii, state.densities))
    keep = d > 0
    if not keep.any():
        return state, 0
    base = Metaballs(c[keep], r[keep], d[keep])
    grown_n = 2 * n if allowed is not None else n
    cfg = GrowthConfig(levels=1, n_balls=len(base) + grown_n, radius_ratio=float(options.detail_radius_ratio),
                       radius_jitter=0.3, radius_shrink=0.0, density_ratio=float(options.detail_density_ratio),
                       density_jitter=0.1, normal_offset=0.125, flat_bottom=0.0, upward_bias=0.0,
                       iso_level=0.1 * float(base.densities.mean()), mc_resolution=64)
    grown = grow(base, cfg, seed=int(seed))[-1]
    kc, kr, kd = (np.array(a[len(base):]) for a in (grown.centres, grown.radii, grown.densities))
    unseen = 0
    if allowed is not None:
        ok = np.asarray(allowed(torch.tensor(kc, dtype=torch.float64)), dtype=bool)
        unseen = int((~ok).sum())
        idx = np.flatnonzero(ok)[:n]
        kc, kr, kd = kc[idx], kr[idx], kd[idx]
    added = int(kr.shape[0])
    if added == 0:
        return state, 0
    like = state.centres
    to = dict(dtype=like.dtype, device=like.device)
    state = state.with_balls(torch.cat([state.centres, torch.tensor(kc, **to)]),
                             torch.cat([state.radii, torch.tensor(kr, **to)]),
                             torch.cat([state.densities, torch.tensor(kd, **to)]))
    log.append(dict(stage=stage, action="detail", added=added, now=state.num_balls,
                    radius_km=round(float(kr.mean()), 5), grown=grown_n, not_seen_by_the_loss=unseen,
                    criterion=(f"fractal growth (cloudfit.modelling.grow, one level) on the fitted balls' isosurface, "
                               f"radius ratio {options.detail_radius_ratio:g}, density ratio {options.detail_density_ratio:g}, "
                               f"seed {seed}; children whose centres no view's weighted pixels see are dropped")))
    return state, added


def seen_by_loss(views):
    """views: [(model, target)] -> callable((K, 3) float64 points km) -> (K,) bool numpy: the points
    in front of some view's camera that project onto one of its pixels with loss weight > 0."""

    def allowed(points: torch.Tensor) -> np.ndarray:
        ok = np.zeros(points.shape[0], dtype=bool)
        for model, target in views:
            cam = _camera_float64(model, target.width, target.height)
            fwd = cam.basis()[2]
            front = (((points - cam.position) * fwd).sum(-1) > 0).numpy()
            px = cam.project(points).numpy()
            ix, iy = np.floor(px[:, 0]).astype(np.int64), np.floor(px[:, 1]).astype(np.int64)
            inside = front & (ix >= 0) & (ix < target.width) & (iy >= 0) & (iy < target.height)
            w = np.zeros(points.shape[0])
            w[inside] = np.asarray(target.weight)[iy[inside], ix[inside]]
            ok |= inside & (w > 0)
        return ok

    return allowed


def prune_unseen(state, objective_factory, allowed, options: FitOptions, log: list, stage: int):
    """At the end of a fit: remove the balls whose centres no view's weighted pixels see
    (``allowed``, from ``seen_by_loss``) where removing one raises the image loss by less than
    ``prune_tol`` (each tested alone against the full cloud; never the last ball). A ball that drifted
    into a photo's ignored ground during the last stage is unconstrained there, costs nothing, and
    would be drawn in the fitted image; the prune tests between stages cannot catch it. (The two
    balls in Cu-N017's ground strip reach weighted pixels and are kept: docs/fitting.md, Photos.)"""
    B = state.num_balls
    if B <= 1:
        return state
    unseen = np.flatnonzero(~np.asarray(allowed(state.centres.detach().double().cpu()), dtype=bool))
    if unseen.size == 0:
        return state

    base = _image_loss(objective_factory, state)
    incs = {b: (_image_loss(objective_factory, _without(state, [b])) - base) / max(base, 1e-30) for b in unseen.tolist()}
    drop = sorted(b for b, inc in incs.items() if inc < options.prune_tol)[: B - 1]
    log.append(dict(stage=stage, action="prune unseen", tested=sorted(incs), balls=drop,
                    loss_increase=[float(incs[b]) for b in drop], now=B - len(drop),
                    criterion=f"centre seen by no view's weighted pixels and relative loss increase < {options.prune_tol}"))
    return _without(state, drop) if drop else state
