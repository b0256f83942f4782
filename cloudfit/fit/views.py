"""Several views of one cloud (tomography): targets, the summed objective, the 3-D density error.

A multi-view fit shares every parameter (balls, optics, sun, exposure) between the views; only the
camera (and, for photos, the fixed background image) differs. The objective is the sum of the views'
losses, each normalised by its own target (``losses.LossFunction``), so every view weighs the same
whatever its brightness; the ridge and the priors are counted once. The least-squares residual
vector is the views' image residuals one after the other, then the ridge, then the priors.

Scene files give one ``[[camera]]`` table per view (``cloudfit.scene``); ``load_views`` pairs the
i-th image with the i-th camera.
"""

from __future__ import annotations

import numpy as np
import torch

from cloudfit.errors import CloudfitInputError


def load_views(paths: list, scene, mask=None, max_size: int = 128, kind: str = "auto") -> list:
    """One ``Target`` per image, the i-th seen by the scene's i-th camera.

    Args:
        paths: N target images (EXR/PNG renders of the scene's views, in [[camera]] order).
        scene: scene TOML path or SceneConfig with N ``[[camera]]`` tables.
        mask: optional mask file (one view only).
    """
    from cloudfit.fit.targets import load_target
    from cloudfit.scene import SceneConfig, load_scene

    if len(paths) == 1:
        return [load_target(paths[0], scene=scene, mask=mask, max_size=max_size, kind=kind)]
    if scene is None:
        raise CloudfitInputError("several target images need the scene with their cameras", key="--scene",
                                 expected="--scene SCENE.toml with one [[camera]] table per image", got=None)
    if mask is not None:
        raise CloudfitInputError("--mask applies to one target image", key="--mask",
                                 expected="no --mask with several targets", got=mask)
    cfg = scene if isinstance(scene, SceneConfig) else load_scene(scene)
    if cfg.num_views != len(paths):
        raise CloudfitInputError("the number of target images differs from the scene's cameras", file=cfg.source,
                                 key="camera", expected=f"{len(paths)} [[camera]] tables (one per image, in order)",
                                 got=f"{cfg.num_views} camera(s)")
    views = [load_target(p, scene=cfg.view(i), max_size=max_size, kind=kind) for i, p in enumerate(paths)]
    kinds = {v.kind for v in views}
    if kinds != {"render"}:
        raise CloudfitInputError("multi-view fits take renders with known cameras", key="TARGET",
                                 expected="EXR/PNG renders of the scene's [[camera]] views", got=sorted(kinds))
    return views


class MultiViewObjective:
    """The sum of per-view ``losses.Objective``s that share one parameter vector.

    ``views[0]`` carries the ridge and the priors; the other views have neither. Attributes that
    a single-view caller reads (``model``, ``data``, ``loss_fn``, ``resolution``) are view 0's."""

    def __init__(self, views: list):
        if not views:
            raise ValueError("MultiViewObjective needs at least one view")
        self.views = list(views)
        v0 = self.views[0]
        self.params, self.base = v0.params, v0.base
        self.model, self.data, self.loss_fn, self.resolution = v0.model, v0.data, v0.loss_fn, v0.resolution

    # --- what the solvers and the fit loop use -------------------------------------------------
    @property
    def least_squares(self) -> bool:
        return all(v.least_squares for v in self.views)

    @property
    def priors(self):
        return self.views[0].priors

    @property
    def prior_weight(self) -> float:
        return self.views[0].prior_weight

    @property
    def reg_weight(self) -> float:
        return self.views[0].reg_weight

    @property
    def u_prior(self):
        return self.views[0].u_prior

    @property
    def evaluations(self) -> int:
        return sum(v.evaluations for v in self.views)

    def with_prior_weight(self, weight: float) -> "MultiViewObjective":
        self.views[0].with_prior_weight(weight)
        return self

    def image(self, u: torch.Tensor):
        """View 0's (image, alpha)."""
        return self.views[0].image(u)

    def images(self, u: torch.Tensor) -> list:
        """[(image (H_i, W_i, 3), alpha (H_i, W_i))] of every view."""
        return [v.image(u) for v in self.views]

    def residual_images(self, u: torch.Tensor) -> list:
        """Per view, the (T, H_i, W_i, C) image residuals."""
        return [v.residual_images(u) for v in self.views]

    def image_residuals(self, u: torch.Tensor) -> torch.Tensor:
        return torch.cat([v.loss_fn.residuals(v.image(u)[0]).to(u.dtype) for v in self.views])

    def _reg(self, u):
        return self.views[0]._reg(u)

    def _prior(self, u):
        return self.views[0]._prior(u)

    def prior_z(self, u):
        return self.views[0].prior_z(u)

    def residuals(self, u: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.image_residuals(u), self._reg(u), self._prior(u)])

    def num_image_residuals(self) -> int:
        return sum(v.num_image_residuals() for v in self.views)

    def num_ridge_residuals(self) -> int:
        return self.views[0].num_ridge_residuals()

    def num_prior_residuals(self) -> int:
        return self.views[0].num_prior_residuals()

    def num_residuals(self) -> int:
        return self.num_image_residuals() + self.num_ridge_residuals() + self.num_prior_residuals()

    def loss(self, u: torch.Tensor) -> torch.Tensor:
        total = self.views[0].loss(u)
        for v in self.views[1:]:
            total = total + v.loss(u)
        return total

    def image_only_loss(self, u: torch.Tensor) -> float:
        return float(sum(v.image_only_loss(u) for v in self.views))


def objective_views(objective) -> list:
    """The per-view objectives of an objective (itself for a single view)."""
    return list(objective.views) if isinstance(objective, MultiViewObjective) else [objective]


def density_volume_error(fitted_balls, true_balls, extinction_fit: float, extinction_true: float,
                         resolution: int = 64, margin_voxels: float = 1.0) -> dict:
    """The fitted extinction field against the truth's, on one voxel grid around both clouds.

    Args:
        fitted_balls, true_balls: (centres (B, 3) km, radii (B,) km, densities (B,)) each.
        extinction_fit, extinction_true: extinction_scale (1/km) of each; the compared field is
            extinction x density (1/km), so a density traded for extinction counts as equal.
        resolution: voxels along the grid's longest axis.

    Returns dict(rel_rmse = ||b_fit - b_true|| / ||b_true|| over the voxels where either is
    non-zero, bias = sum(b_fit - b_true) / sum(b_true), voxels, resolution)."""
    from forward.metaballs import grid_spec_for_metaballs, voxelize_metaballs

    def as_t(balls):
        c, r, d = (torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=torch.float64) for x in balls)
        return c.reshape(-1, 3), r.reshape(-1), d.reshape(-1)

    cf, rf, df = as_t(fitted_balls)
    ct, rt, dt = as_t(true_balls)
    spec = grid_spec_for_metaballs(torch.cat([cf, ct]), torch.cat([rf, rt]), int(resolution), margin_voxels)
    with torch.no_grad():
        bf = float(extinction_fit) * voxelize_metaballs(cf, rf, df, spec) if cf.shape[0] else None
        bt = float(extinction_true) * voxelize_metaballs(ct, rt, dt, spec)
    return field_error(torch.zeros_like(bt) if bf is None else bf, bt, resolution)


def field_error(fitted: torch.Tensor, true: torch.Tensor, resolution: int) -> dict:
    """Relative RMSE and bias of a fitted extinction field (1/km) against the truth's, both sampled
    on the same voxels: dict(rel_rmse = ||b_fit - b_true|| / ||b_true|| over the voxels where either
    is non-zero, bias = sum(b_fit - b_true) / sum(b_true), voxels, resolution)."""
    sel = (fitted > 0) | (true > 0)
    diff = (fitted - true)[sel]
    return dict(rel_rmse=float(diff.norm() / true[sel].norm().clamp_min(1e-30)),
                bias=float(diff.sum() / true.sum().clamp_min(1e-30)), voxels=int(sel.sum()), resolution=int(resolution))


def render_scene_views(scene_dict: dict, name: str = "synthetic") -> list:
    """Render every ``[[camera]]`` view of a scene dictionary: one render target (with its truth)
    per view (``targets.render_scene_target``)."""
    from cloudfit.fit.targets import render_scene_target

    cams = scene_dict["camera"] if isinstance(scene_dict["camera"], list) else [scene_dict["camera"]]
    return [render_scene_target({**scene_dict, "camera": dict(c)}, name=f"{name}:view{i}") for i, c in enumerate(cams)]


def orbit_cameras(n: int, distance_km: float = 6.0, look_at=(0.0, 0.0, 1.55), height_km: float = 1.2,
                  span_deg: float = 120.0, fov_deg: float = 30.0, size: int = 64, start_deg: float = -90.0) -> list:
    """``n`` camera tables on a horizontal arc around ``look_at`` (azimuths ``start_deg`` +- span/2,
    counter-clockwise from +x; the default first view is the built-in target's, from -y)."""
    import math

    out = []
    for i in range(n):
        a = math.radians(start_deg + (0.0 if n == 1 else span_deg * (i / (n - 1) - 0.5)))
        pos = [look_at[0] + distance_km * math.cos(a), look_at[1] + distance_km * math.sin(a), height_km]
        out.append(dict(position=pos, look_at=list(look_at), up=[0.0, 0.0, 1.0], fov_deg=fov_deg,
                        width=int(size), height=int(size)))
    return out
