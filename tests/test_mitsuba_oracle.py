"""Mitsuba 3 volpath as an independent oracle (cloudfit/mitsuba_export.py): the exporter's
conventions (camera, sun direction, grid placement, phase tables) reproduce cloudfit's single
scattering, and cloudfit's own Monte Carlo agrees with Mitsuba's multiple scattering.

Skipped where mitsuba is not installed (it is in the test extra). Uses llvm_ad_rgb where a libLLVM
is found (Debian's libllvm19), scalar_rgb otherwise; either way a few seconds."""

import numpy as np
import pytest
import torch

mi = pytest.importorskip("mitsuba")

from cloudfit.mitsuba_export import render_mitsuba, scene_dict  # noqa: E402
from forward.camera import PinholeCamera  # noqa: E402
from forward.grid import DensityGrid  # noqa: E402
from forward.lights import ConstantSky, Medium, Sun  # noqa: E402
from forward.metaballs import grid_spec_for_metaballs, voxelize_metaballs  # noqa: E402
from forward.render import RenderSettings, render  # noqa: E402

D = torch.float64


def _scene():
    c = torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.1, 0.15], [-0.25, -0.1, 0.2]], dtype=D)
    r = torch.tensor([0.4, 0.3, 0.25], dtype=D)
    d = torch.tensor([1.0, 0.8, 0.6], dtype=D)
    spec = grid_spec_for_metaballs(c, r, 24)
    grid = DensityGrid(voxelize_metaballs(c, r, d, spec), spec)
    # off-axis camera and a sun from the left: a mirrored or rotated export would not match
    cam = PinholeCamera(torch.tensor([0.6, -2.5, 0.6], dtype=D), torch.tensor([0.0, 0.0, 0.05], dtype=D),
                        torch.tensor([0.0, 0.0, 1.0], dtype=D), 30.0, 32, 24)
    s = torch.tensor([-0.5, -0.3, 0.8], dtype=D)
    sun = Sun(s / s.norm(), torch.tensor([1.0, 0.9, 0.8], dtype=D))
    return grid, cam, sun


def _blocks(img, b=4):
    H, W = img.shape[0] // b * b, img.shape[1] // b * b
    return img[:H, :W].reshape(H // b, b, W // b, b, -1).mean(axis=(1, 3))


@pytest.mark.parametrize("phase, g, rf", [("henyey_greenstein", 0.7, 0.0), ("cornette_shanks", 0.7, 0.05)])
def test_single_scattering_matches_mitsuba(phase, g, rf):
    grid, cam, sun = _scene()
    sky = ConstantSky(torch.zeros(3, dtype=D))
    med = Medium(torch.tensor(8.0, dtype=D), 0.9, g, phase, rf)
    ours = render(grid, med, sun, sky, cam, RenderSettings(step_voxels=0.25)).radiance.numpy()
    mit = render_mitsuba(grid, med, sun, sky, cam, spp=1024, max_depth=2, seed=1)
    cloud = _blocks(ours).mean(-1) > 0.05 * ours.max()
    bo, bm = _blocks(ours)[cloud], _blocks(mit)[cloud]
    assert abs(bm.mean() / bo.mean() - 1.0) < 0.015
    assert float(np.sqrt(((bm - bo) ** 2).mean()) / bo.mean()) < 0.05
    # the same comparison fails for a mirrored phase function (a reversed tabphase table) or image
    med_rev = Medium(torch.tensor(8.0, dtype=D), 0.9, -g, phase, rf)
    rev = render_mitsuba(grid, med_rev, sun, sky, cam, spp=256, max_depth=2, seed=2)
    assert abs(_blocks(rev)[cloud].mean() / bo.mean() - 1.0) > 0.1
    assert float(np.sqrt(((_blocks(mit[:, ::-1])[cloud] - bo) ** 2).mean()) / bo.mean()) > 0.1


def test_constant_sky_and_transmittance_match_mitsuba():
    """Sky seen through the cloud (order 0) plus the sky light it scatters once: a constant sky
    and no sun, single scattering only; cloudfit's MC gives the same per-order split."""
    from forward.montecarlo import MonteCarloSettings, render_reference

    grid, cam, _ = _scene()
    sun = Sun(torch.tensor([0.0, 0.0, 1.0], dtype=D), torch.zeros(3, dtype=D))
    sky = ConstantSky(torch.tensor([0.2, 0.3, 0.5], dtype=D))
    med = Medium(torch.tensor(8.0, dtype=D), 0.9, 0.7, "henyey_greenstein", 0.0)
    mit = render_mitsuba(grid, med, sun, sky, cam, spp=1024, max_depth=2, seed=3)
    mc = render_reference(grid, med, sun, sky, cam, MonteCarloSettings(samples_per_pixel=1024, max_order=2,
                                                                       truncate_at_max_order=True, seed=4))
    ours01 = (mc.per_order[0] + mc.per_order[1]).numpy()
    rel = np.abs(_blocks(mit) - _blocks(ours01)) / _blocks(ours01)
    assert float(rel.mean()) < 0.02 and float(rel.max()) < 0.08


def test_multiple_scattering_monte_carlo_matches_mitsuba():
    """All orders at albedo 0.95: cloudfit's path tracer and Mitsuba volpath (Russian roulette off)
    agree within their combined noise, for the image mean and on 4x4 blocks (each reference's noise
    from its own samples: cloudfit's standard error, Mitsuba's two independent halves)."""
    from forward.montecarlo import MonteCarloSettings, render_reference

    grid, cam, sun = _scene()
    sky = ConstantSky(torch.zeros(3, dtype=D))
    med = Medium(torch.tensor(12.0, dtype=D), 0.95, 0.7, "henyey_greenstein", 0.0)
    passes = np.stack([render_mitsuba(grid, med, sun, sky, cam, spp=1024, seed=10 + k) for k in range(8)])
    mit = passes.mean(0)
    mc = render_reference(grid, med, sun, sky, cam, MonteCarloSettings(samples_per_pixel=2048, max_order=8, seed=5))
    ours = mc.radiance.numpy()
    # the multiply scattered light is what is compared: it is most of the image here
    single = render_mitsuba(grid, med, sun, sky, cam, spp=256, max_depth=2, seed=30)
    cloud = _blocks(ours).mean(-1) > 0.05 * ours.max()
    assert float(_blocks(single)[cloud].mean() / _blocks(ours)[cloud].mean()) < 0.7
    bm, bo = _blocks(mit)[cloud], _blocks(ours)[cloud]
    # Mitsuba's noise from its 8 independent passes (heavy-tailed at this albedo: two halves
    # under-estimate it), cloudfit's from its per-pixel standard error
    pass_blocks = np.stack([_blocks(p)[cloud] for p in passes])
    var_m = pass_blocks.var(0, ddof=1) / len(passes)
    var_o = _blocks(mc.stderr.numpy() ** 2)[cloud] / 16.0
    z = (bm - bo) / np.sqrt(var_m + var_o + 1e-30)
    means = pass_blocks.mean(axis=(1, 2))
    sigma_mean = float(np.sqrt(means.var(ddof=1) / len(passes) + (var_o.sum() / bm.size**2)))
    assert sigma_mean < 0.03 * float(bo.mean())  # the comparison can resolve a few per cent
    assert abs(float(bm.mean() - bo.mean())) < 4.0 * sigma_mean
    assert float(np.median(np.abs(z))) < 1.5 and float((np.abs(z) > 4).mean()) < 0.05


def _sky_only(sky, cam, spp=16):
    """Mitsuba's image of the sky alone (the exported scene without its cloud)."""
    from cloudfit.mitsuba_export import mitsuba_module

    m = mitsuba_module()
    grid, _, sun = _scene()
    med = Medium(torch.tensor(8.0, dtype=D), 0.9, 0.7, "henyey_greenstein", 0.0)
    d = scene_dict(grid, med, Sun(sun.direction, torch.zeros(3, dtype=D)), sky, cam, spp=spp, mi=m)
    del d["cloud"]
    return np.asarray(m.render(m.load_dict(d), spp=spp, seed=0), dtype=np.float64)[..., :3]


def test_atmosphere_sky_exports_as_a_rotated_envmap():
    """The atmosphere's sky as a Mitsuba envmap: each pixel of Mitsuba's image of the sky alone is
    cloudfit's ``sky.radiance`` towards it (within the pixel's footprint and the map's bilinear
    lookup); the same image mirrored, or the sun's azimuth moved by 90 degrees, does not match."""
    from forward.atmosphere import AtmosphereSky
    from forward.lights import direction_from_angles

    sun_dir = direction_from_angles(torch.tensor(20.0, dtype=D), torch.tensor(35.0, dtype=D))
    sky = AtmosphereSky(sun_dir, altitude_km=1.0, ground_albedo=torch.tensor(0.1, dtype=D))
    # looking 26 degrees to the left of the sun's azimuth, down over the horizon: the aureole, the
    # blue sky and the ground are all in the frame, and none of them is left-right symmetric
    look = direction_from_angles(torch.tensor(6.0, dtype=D), torch.tensor(35.0 + 26.0, dtype=D))
    cam = PinholeCamera(torch.zeros(3, dtype=D), look, torch.tensor([0.0, 0.0, 1.0], dtype=D), 70.0, 40, 30)
    mit = _sky_only(sky, cam)
    _, dirs = cam.generate_rays()
    ours = sky.radiance(dirs).numpy()
    rel = (np.abs(mit - ours) / ours).max(-1)
    # away from the horizon, whose sharp edge a pixel's footprint straddles (one pixel is 2.3 deg)
    clear = np.abs(dirs[..., 2].numpy()) > np.sin(np.radians(3.0))
    assert float(np.median(rel[clear])) < 0.01 and float(np.quantile(rel[clear], 0.95)) < 0.05

    def worst(img):  # the 99th percentile of the relative difference: the aureole's pixels
        return float(np.quantile((np.abs(img - ours) / ours).max(-1)[clear], 0.99))

    assert worst(mit) < 0.1
    assert worst(mit[:, ::-1]) > 0.2
    rotated = AtmosphereSky(direction_from_angles(torch.tensor(20.0, dtype=D), torch.tensor(35.0 + 90.0, dtype=D)),
                            altitude_km=1.0, ground_albedo=torch.tensor(0.1, dtype=D))
    assert worst(_sky_only(rotated, cam)) > 0.2


def test_envmap_rows_sit_where_mitsuba_looks_them_up():
    """A sky linear in elevation, on a coarse 64 x 32 map, looked up by Mitsuba at 70 and -40 deg:
    exact (bilinear in a linear pattern) only if the rows sit at Mitsuba's lookup elevations (the
    pixel-centre rows of sky_export were 1.8 % off at 70 deg)."""
    from cloudfit.mitsuba_export import ENVMAP_TO_WORLD, envmap_image, mitsuba_module

    m = mitsuba_module()
    T = m.ScalarTransform4f

    def sky(d):
        return (2.0 + torch.asin(d[..., 2:3].clamp(-1, 1))).expand(*d.shape[:-1], 3)

    env = {"type": "envmap", "bitmap": m.Bitmap(envmap_image(sky, 64, 32)), "to_world": T([list(r) for r in ENVMAP_TO_WORLD])}
    for el in (70.0, -40.0):
        z = np.tan(np.radians(el)) * np.hypot(0.3, 0.2)
        scene = m.load_dict({"type": "scene", "integrator": {"type": "path"}, "env": env, "sensor": {
            "type": "perspective", "fov": 0.5, "to_world": T().look_at(origin=[0, 0, 0], target=[0.3, 0.2, z], up=[0, 0, 1]),
            "film": {"type": "hdrfilm", "width": 1, "height": 1, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": 4}}})
        got = float(np.asarray(m.render(scene))[0, 0, 0])
        assert got == pytest.approx(2.0 + np.radians(el), rel=3e-3), el


def test_constant_sky_with_its_own_ground_exports_as_an_envmap():
    sky = ConstantSky(torch.tensor([0.2, 0.3, 0.5], dtype=D), torch.tensor([0.05, 0.04, 0.03], dtype=D))
    cam = PinholeCamera(torch.zeros(3, dtype=D), torch.tensor([1.0, 0.0, 0.0], dtype=D),
                        torch.tensor([0.0, 0.0, 1.0], dtype=D), 60.0, 16, 16)
    mit = _sky_only(sky, cam)
    np.testing.assert_allclose(mit[:6], np.broadcast_to([0.2, 0.3, 0.5], mit[:6].shape), rtol=1e-3)
    np.testing.assert_allclose(mit[-6:], np.broadcast_to([0.05, 0.04, 0.03], mit[-6:].shape), rtol=1e-3)


def test_exporter_refuses_what_it_cannot_express():
    from cloudfit.errors import CloudfitInputError

    grid, cam, sun = _scene()
    med = Medium(torch.tensor(8.0, dtype=D), 0.9, 0.7, "henyey_greenstein", 0.0)
    with pytest.raises(CloudfitInputError, match="cannot be exported"):
        scene_dict(grid, med, sun, object(), cam)

    class NegativeSky:
        def radiance(self, directions):
            return -torch.ones(*directions.shape[:-1], 3, dtype=directions.dtype)

    with pytest.raises(CloudfitInputError, match="non-negative"):
        scene_dict(grid, med, sun, NegativeSky(), cam)
