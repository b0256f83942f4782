"""The voxel texture round after a fit (``FitOptions.texture_iters``, ``cloudfit.fit.texture``)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cloudfit.fit import FitOptions, fit, load_target
from cloudfit.fit.losses import LossFunction, build_levels
from cloudfit.fit.setup import build_model
from cloudfit.fit.texture import TEXTURE_CHECKPOINT, texture_round

from test_fit import quick, tiny_target

PHOTOS = Path(__file__).resolve().parents[2] / "shared" / "photos"


@pytest.fixture(scope="module", autouse=True)
def _threads():
    torch.set_num_threads(1)


def _views(target, options, dtype="float32"):
    opts = options.replace(dtype=dtype)
    model, _, _ = build_model(target, opts)
    data = build_levels(target.image, target.weight, target.cloud, 1, model.dtype)[0]
    return [(model, data, LossFunction({"l2": 1.0}, data))]


def test_defaults_by_target_kind():
    assert FitOptions().texture_iters_for("photo") == 100
    assert FitOptions().texture_iters_for("render") == 0
    assert FitOptions(texture_iters=3).texture_iters_for("render") == 3


def test_texture_round_lowers_the_loss_and_its_scene_renders_the_fit_image(tmp_path):
    """A one-ball fit of a three-ball cloud leaves texture to fit: the round lowers the image loss
    and the cloud RMSE below the metaball model's (kept in metrics["metaball"]); its grid and scene
    are written, and rendering that scene gives fit.exr exactly; a rerun without the round into the
    same folder removes them."""
    from cloudfit.imageio import read_exr
    from cloudfit.scene import build_scene, load_scene
    from forward.render import render

    target = tiny_target(2, n=3, size=24, res=16)
    res = fit(target, quick(max_balls=1, iters=[6, 6], texture_iters=8), outdir=tmp_path, progress=False)
    tex = res.info["texture"]
    assert tex["iterations"] == 8 and tex["stopped_by"] == "texture_iters"
    assert tex["image_loss"] < 0.8 * tex["image_loss_start"]
    assert res.metrics["cloud_rel_rmse"] < 0.8 * res.metrics["metaball"]["cloud_rel_rmse"]
    assert "voxel texture round: 8 iterations" in res.summary()
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["info"]["texture"]["iterations"] == 8 and "metaball" in rep["metrics"]
    cfg = load_scene(tmp_path / "fitted_scene_texture.toml")
    assert cfg.density.grid_file is not None
    st = build_scene(cfg, device="cpu", dtype=torch.float32)
    out = render(st.density, st.medium, st.sun, st.sky, st.camera, st.settings, st.ray_hull())
    fit_img = read_exr(tmp_path / "fit.exr")["RGB"]
    np.testing.assert_allclose(out.radiance.numpy(), fit_img, rtol=1e-5, atol=1e-7)
    assert not (tmp_path / TEXTURE_CHECKPOINT).exists()
    fit(target, quick(max_balls=1, iters=[6, 6], texture_iters=0), outdir=tmp_path, progress=False)
    assert not (tmp_path / "fitted_density.npz").exists() and not (tmp_path / "fitted_scene_texture.toml").exists()


def test_texture_round_is_killed_and_resumed_bit_identically(tmp_path):
    """Killed after 4 of 7 iterations and resumed: the same densities and losses bit for bit, with
    the full model (discrete ordinates, whose GMRES solves warm-start from the previous render inside
    ``warm_starts()`` as in a fit: the round starts its solves cold at every checkpoint, and the
    resumed one finds a cache that other solves have filled); the resumed round really ran 3."""
    from forward.krylov import warm_starts

    target = tiny_target(2, n=3, size=24, res=16)
    opts = quick(max_balls=1, iters=[6, 6], texture_iters=7, checkpoint_every=2)
    state = fit(target, opts.replace(texture_iters=0), progress=False).state
    views = _views(target, opts.replace(model="full"))
    assert views[0][0].settings.multiple_scattering == "discrete_ordinates"
    with warm_starts():
        ref = texture_round(views, state, opts)
    with warm_starts():
        killed = texture_round(views, state, opts, outdir=tmp_path, fingerprint="abc", stop_after=4)
    assert killed.info.get("killed") and (tmp_path / TEXTURE_CHECKPOINT).is_file()
    with warm_starts():
        views[0][0].render(state, target.width, target.height)  # other solves fill the cache
        resumed = texture_round(views, state, opts, outdir=tmp_path, fingerprint="abc", resume=True)
    assert resumed.info["resumed_from"] == 4 and ref.info["resumed_from"] == 0
    assert resumed.info["iterations"] == ref.info["iterations"] == 7
    assert torch.equal(resumed.density.values, ref.density.values)
    assert [h["image_loss"] for h in resumed.history] == [h["image_loss"] for h in ref.history]
    assert not (tmp_path / TEXTURE_CHECKPOINT).exists()


def test_texture_checkpoint_of_another_fit_or_unreadable_is_not_taken_up(tmp_path):
    target = tiny_target(2, n=3, size=24, res=16)
    opts = quick(max_balls=1, iters=[4, 4], texture_iters=5, checkpoint_every=2)
    state = fit(target, opts.replace(texture_iters=0), progress=False).state
    views = _views(target, opts)
    texture_round(views, state, opts, outdir=tmp_path, fingerprint="abc", stop_after=2)
    other = texture_round(views, state, opts, outdir=tmp_path, fingerprint="xyz", resume=True)
    assert other.info["resumed_from"] == 0 and other.info["iterations"] == 5
    (tmp_path / TEXTURE_CHECKPOINT).write_bytes(b"not a checkpoint")
    fresh = texture_round(views, state, opts, outdir=tmp_path, fingerprint="abc", resume=True)
    assert fresh.info["resumed_from"] == 0 and fresh.info["iterations"] == 5
    assert not (tmp_path / TEXTURE_CHECKPOINT).exists()


def test_texture_round_stops_at_its_time_limit():
    target = tiny_target(2, n=3, size=24, res=16)
    opts = quick(max_balls=1, iters=[4, 4], texture_iters=1000, texture_time_limit_s=1.0)
    state = fit(target, opts.replace(texture_iters=0), progress=False).state
    out = texture_round(_views(target, opts), state, opts)
    assert out.info["stopped_by"] == "texture_time_limit_s" and 0 < out.info["iterations"] < 1000


@pytest.mark.skipif(not (PHOTOS / "ccsn_Cu-N091.jpg").is_file(), reason="shared photos not present")
def test_photo_texture_gradient_matches_finite_differences():
    """The loss of a photo's textured cloud (the photo's sky as background, exposure on the sun's
    light only) is differentiable in every voxel: autograd's directional derivative equals a central
    difference, float64, full model (discrete ordinates with sky light)."""
    import torch.nn.functional as F

    from cloudfit.fit.params import softplus_inv
    from cloudfit.fit.setup import initial_state
    from forward.grid import DensityGrid

    target = load_target(PHOTOS / "ccsn_Cu-N091.jpg", max_size=16, kind="photo")
    opts = FitOptions(max_balls=3, grid_resolution=10, dtype="float64")
    model, base, _ = build_model(target, opts)
    data = build_levels(target.image, target.weight, target.cloud, 1, model.dtype)[0]
    loss_fn = LossFunction({"l2": 1.0}, data)
    state, _, _ = initial_state(target, model, base, opts)
    assert model.background == "image" and model.settings.multiple_scattering != "none"
    # the ordinates' GMRES solves to ordinates_tol (1e-3 in fits): tightly here, so both derivatives are exact
    model.settings = dataclasses.replace(model.settings, ordinates_tol=1e-12)
    grid0 = model.density_grid(state)
    x = softplus_inv(grid0.values.clamp_min(1e-3)).double().requires_grad_(True)

    def loss(xx):
        img, _, _ = model.render_grid(state, DensityGrid(F.softplus(xx), grid0.spec), data.width, data.height, 0, None)
        return loss_fn.total(img)

    (grad,) = torch.autograd.grad(loss(x), x)
    v = torch.randn(x.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    eps = 1e-4
    with torch.no_grad():
        fd = (loss(x + eps * v) - loss(x - eps * v)) / (2 * eps)
    ad = (grad * v).sum()
    assert float(ad.abs()) > 0
    assert abs(float(ad - fd)) < 1e-5 * float(ad.abs()), (float(ad), float(fd))


def test_a_failing_texture_round_leaves_the_metaball_fit(monkeypatch):
    import cloudfit.fit.evaluate as evaluate

    def boom(*args, **kwargs):
        raise MemoryError("no room for the grid")

    target = tiny_target(2, n=3, size=24, res=16)
    ref = fit(target, quick(max_balls=1, iters=[4, 4], texture_iters=0), progress=False)
    monkeypatch.setattr(evaluate, "texture_round", boom)
    res = fit(target, quick(max_balls=1, iters=[4, 4], texture_iters=5), progress=False)
    assert res.success and "no room for the grid" in res.info["texture"]["error"]
    assert res.texture_density is None and "metaball" not in res.metrics
    np.testing.assert_array_equal(res.fit_image, ref.fit_image)


def test_the_round_starts_from_the_balls_and_the_cloud_hull_and_nearly_empty_where_a_view_sees_sky():
    """start_density: the metaballs' density (at least FLOOR_DENSITY) in their support, FLOOR_DENSITY
    in the voxels outside the balls that project onto cloud pixels, FLOOR_OUTSIDE where they project
    onto sky; checked voxel by voxel against each voxel centre's own projection."""
    from cloudfit.fit.texture import FLOOR_DENSITY, FLOOR_OUTSIDE, start_density
    from cloudfit.fit.voxels import cloud_hull

    target = tiny_target(2, n=3, size=24, res=16)
    opts = quick(max_balls=1, iters=[2, 2])
    state = fit(target, opts, progress=False).state
    views = _views(target, opts)
    model, data, _ = views[0]
    with torch.no_grad():
        grid0 = model.density_grid(state)
    rho = start_density(views, grid0)
    balls = grid0.values.double() > 0
    cam = model.camera_for(data.width, data.height)
    hull = cloud_hull(grid0.spec, [cam], [data.cloud])
    assert torch.equal(rho[balls], grid0.values.double()[balls].clamp_min(FLOOR_DENSITY))
    out = ~balls
    assert (hull & out).any() and (~hull & out).any()  # both kinds of empty voxel occur
    assert torch.all(rho[hull & out] == FLOOR_DENSITY) and torch.all(rho[~hull & out] == FLOOR_OUTSIDE)
    # the hull by hand: a voxel centre in view and on a cloud pixel
    pts = grid0.spec.voxel_centres(dtype=torch.float64).reshape(-1, 3)
    cam64 = dataclasses.replace(cam, position=cam.position.double(), look_at=cam.look_at.double(), up=cam.up.double())
    xy = cam64.project(pts)
    cloud = torch.as_tensor(data.cloud)
    for k in torch.randperm(pts.shape[0], generator=torch.Generator().manual_seed(0))[:200].tolist():
        ix, iy = int(np.floor(float(xy[k, 0]))), int(np.floor(float(xy[k, 1])))
        expect = 0 <= ix < cam.width and 0 <= iy < cam.height and bool(cloud[iy, ix])
        assert bool(hull.reshape(-1)[k]) == expect
