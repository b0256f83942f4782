"""Voxel-by-voxel refinement (cloudfit.fit.voxels): a same-model consistency check and finite
gradients at zero density."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import cloudfit
from cloudfit.fit.photo_mask import clean_mask
from cloudfit.fit.targets import Target, random_cloud_scene
from cloudfit.fit.views import orbit_cameras
from cloudfit.fit.voxels import VoxelObjective, carve_mask, grid_volume_error, refine_voxels, softplus_inv, voxel_init
from cloudfit.scene import build_scene, parse_scene
from forward.grid import DensityGrid


@pytest.fixture(scope="module", autouse=True)
def _threads():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _scene(size=24):
    """A 5-ball cloud on a 15x14x16 grid seen by 3 cameras 120 deg apart (14 deg field of view: the
    cloud covers ~half of each 24x24 image), single scattering, no sky light on the cloud."""
    sd = random_cloud_scene(5, n_balls=5, size=size, resolution=16)
    sd["camera"] = orbit_cameras(3, size=size, span_deg=240.0, fov_deg=14.0)
    return parse_scene(sd)


def _targets(cfg, density):
    out = []
    for i in range(cfg.num_views):
        v = cfg.view(i)
        with torch.no_grad():
            res = cloudfit.render(cloudfit.Scene(v), density=density, dtype=torch.float32, device="cpu")
        img, a = res.radiance.double().numpy(), res.alpha.double().numpy()
        out.append(Target(img, clean_mask(a > 0.02), np.ones(a.shape), "render", f"view{i}", v, a))
    return out


def test_same_model_refinement_recovers_a_blurred_scaled_down_cloud():
    """Targets rendered by cloudfit itself from a known grid; the start is that grid blurred twice
    with a 3^3 box and halved. Measured (Adam, 30 iterations, lr 0.2): 3-D error 60.9 % -> 20.7 %,
    bias -50 % -> +5 %, image loss 0.256 -> 0.005, ~7 s on one thread. A start that does not move
    keeps 60.9 %: the thresholds (error at least halved, below 30 %, |bias| < 20 %) fail it."""
    cfg = _scene()
    true = build_scene(cfg, device="cpu", dtype=torch.float32).density
    targets = _targets(cfg, true.values)
    assert all(0.3 < t.cloud.mean() < 0.7 for t in targets)
    k = torch.ones(1, 1, 3, 3, 3) / 27
    blur = F.conv3d(F.conv3d(true.values[None, None], k, padding=1), k, padding=1)[0, 0] * 0.5
    init = DensityGrid(blur, true.spec)
    ext = cfg.medium.extinction_scale
    e0 = grid_volume_error(init, true, ext, ext)
    res = refine_voxels(targets, cfg, init, iters=30, ms_method="none", sky_elements=0, optimizer="adam", lr=0.2)
    e1 = grid_volume_error(res.density, true, ext, ext)
    assert e0["rel_rmse"] > 0.55 and e0["bias"] < -0.45
    assert e1["rel_rmse"] < 0.30 and e1["rel_rmse"] < 0.5 * e0["rel_rmse"], (e0, e1)
    assert abs(e1["bias"]) < 0.20, e1
    assert res.image_loss < 0.05 * res.history[0]["image_loss"]
    assert len(res.history) == 30 and res.density.values.shape == true.values.shape
    assert float(res.density.values.min()) >= 0.0
    # the carved voxels (clear sky in some view) hold no true cloud
    assert res.carved.any() and float(true.values[res.carved].max()) < 0.05


def test_gradients_are_finite_at_zero_density():
    cfg = _scene(size=12)
    spec = build_scene(cfg, device="cpu", dtype=torch.float32).density.spec
    zero = torch.zeros(spec.shape)
    targets = _targets(cfg, build_scene(cfg, device="cpu", dtype=torch.float32).density.values)
    obj = VoxelObjective(targets, cfg, spec, ms_method="diffusion", sky_elements=6)
    rho = zero.clone().requires_grad_(True)  # exactly zero density
    sum(obj.view_losses(rho)).backward()
    assert torch.isfinite(rho.grad).all() and rho.grad.abs().sum() > 0
    x = torch.full(spec.shape, -30.0, requires_grad=True)  # the parameters of a near-empty grid
    sum(obj.view_losses(F.softplus(x))).backward()
    assert torch.isfinite(x.grad).all()
    assert torch.allclose(F.softplus(softplus_inv(torch.tensor([1e-6, 0.5, 30.0]))), torch.tensor([1e-6, 0.5, 30.0]))


def test_voxel_init_and_volume_error_of_the_truth():
    cfg = _scene(size=12)
    balls = ([b["centre"] for b in cfg.density.metaballs], [b["radius"] for b in cfg.density.metaballs],
             [b["density"] for b in cfg.density.metaballs])
    g = voxel_init(balls, resolution=24, margin_voxels=3.0)
    assert max(g.spec.shape) == 24 and float(g.values[:3].abs().max()) == 0.0
    e = grid_volume_error(g, balls, 30.0, 30.0)
    assert e["rel_rmse"] < 0.1 and abs(e["bias"]) < 0.02  # only the trilinear resampling of a 24^3 grid
    cams = [build_scene(cfg.view(i), device="cpu").camera for i in range(3)]
    assert carve_mask(g.spec, cams, [np.zeros((12, 12), bool)] * 3).float().mean() > 0.8  # clear sky everywhere
    assert not carve_mask(g.spec, cams, [np.ones((12, 12), bool)] * 3).any()  # cloud everywhere


def test_cloud_hull_of_several_views():
    """cloud_hull: a voxel is in it if some camera sees it and every camera that sees it sees it on a
    cloud pixel. With all-cloud masks the hull is every voxel some camera sees; one camera's sky
    removes exactly the voxels that camera sees; a camera that does not see a voxel does not veto it."""
    from cloudfit.fit.voxels import _voxels_in_view, cloud_hull

    cfg = _scene(size=12)
    balls = ([b["centre"] for b in cfg.density.metaballs], [b["radius"] for b in cfg.density.metaballs],
             [b["density"] for b in cfg.density.metaballs])
    g = voxel_init(balls, resolution=24, margin_voxels=3.0)
    cams = [build_scene(cfg.view(i), device="cpu").camera for i in range(3)]
    seen = [_voxels_in_view(g.spec, c)[0] for c in cams]
    anyone = seen[0] | seen[1] | seen[2]
    cloud = [np.ones((12, 12), bool)] * 3
    assert torch.equal(cloud_hull(g.spec, cams, cloud), anyone)
    sky_in_0 = [np.zeros((12, 12), bool), cloud[1], cloud[2]]
    hull = cloud_hull(g.spec, cams, sky_in_0)
    assert torch.equal(hull, anyone & ~seen[0])
    assert bool((~seen[0] & (seen[1] | seen[2])).any())  # some voxels only the other cameras see: kept


def test_the_discrepancy_principle_stops_at_the_noise_loss_and_noise_image_loss_is_exact():
    """noise_image_loss: a target plus noise n scores sum w n^2 / sum w t^2 per view (checked by
    hand); refine_voxels(noise_loss=L) stops at the first evaluation whose image loss is <= L and
    returns that iterate, not the lowest loss it would have reached."""
    from cloudfit.fit.voxels import noise_image_loss

    cfg = _scene(size=16)
    true = build_scene(cfg, device="cpu", dtype=torch.float32).density
    targets = _targets(cfg, true.values)
    rng = np.random.default_rng(0)
    noise = [0.05 * float(t.image[t.cloud].mean()) * rng.standard_normal(t.image.shape) for t in targets]
    by_hand = sum(float((t.weight[..., None] * n ** 2).sum() / (t.weight[..., None] * t.image ** 2).sum())
                  for t, n in zip(targets, noise, strict=True))
    assert noise_image_loss(targets, noise) == pytest.approx(by_hand, rel=1e-9)
    k = torch.ones(1, 1, 3, 3, 3) / 27
    init = DensityGrid(F.conv3d(true.values[None, None], k, padding=1)[0, 0] * 0.5, true.spec)
    kw = dict(ms_method="none", sky_elements=0, optimizer="adam", lr=0.2)
    free = refine_voxels(targets, cfg, init, iters=12, **kw)
    losses = [h["image_loss"] for h in free.history]
    level = 0.5 * (losses[2] + losses[3])  # between the 3rd and the 4th evaluation's image loss
    assert losses[2] > level > losses[3] > free.image_loss
    stopped = refine_voxels(targets, cfg, init, iters=12, noise_loss=level, **kw)
    assert len(stopped.history) == 4 and stopped.info["stopped_by"] == "noise_loss"
    assert stopped.image_loss == pytest.approx(losses[3], rel=1e-6) and stopped.info["discrepancy"]["evaluation"] == 4
