"""The multi-view start from the views' visual hull (cloudfit.fit.hull_init): the hull against the
Steinmetz solid, the sphere packing against a ball, the amount of cloud kept, and the driver's choice."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cloudfit.fit import FitOptions, build_model, initial_state
from cloudfit.fit.hull_init import hull_balls, integrated_density, pack_spheres, visual_hull
from cloudfit.fit.targets import random_cloud_scene
from cloudfit.fit.views import orbit_cameras, render_scene_views
from forward.camera import PinholeCamera
from forward.grid import GridSpec


@pytest.fixture(scope="module", autouse=True)
def _threads():
    torch.set_num_threads(1)


def _camera(position, up, size=96, fov=2.0):
    t = torch.tensor
    return PinholeCamera(t(position, dtype=torch.float64), t([0.0, 0.0, 0.0], dtype=torch.float64),
                         t(up, dtype=torch.float64), fov, size, size)


def _sphere_mask(cam: PinholeCamera, radius: float) -> np.ndarray:
    """(H, W) bool: the pixels whose centre ray passes within ``radius`` of the origin."""
    o, d = cam.generate_rays()
    t = -(o * d).sum(-1, keepdim=True)
    return ((o + t * d).norm(dim=-1) < radius).numpy()


def test_three_orthogonal_views_of_a_sphere_carve_the_steinmetz_solid():
    """Nearly orthographic views (2 deg field of view from 100 km) along x, y and z of a sphere of
    radius r: the visual hull is the intersection of three cylinders of radius r, volume
    8 (2 - sqrt 2) r^3 = 4.686 r^3 (the sphere: 4.189 r^3)."""
    r = 1.0
    cams = [_camera([100.0, 0.0, 0.0], [0.0, 0.0, 1.0]), _camera([0.0, 100.0, 0.0], [0.0, 0.0, 1.0]),
            _camera([0.0, 0.0, 100.0], [0.0, 1.0, 0.0])]
    clouds = [_sphere_mask(c, r) for c in cams]
    spec = GridSpec((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5), (60, 60, 60))
    hull = visual_hull(spec, cams, clouds, dilate_px=0)
    volume = hull.sum() * math.prod(spec.spacing)
    assert volume == pytest.approx(8.0 * (2.0 - math.sqrt(2.0)) * r**3, rel=0.03)
    one = visual_hull(spec, cams[:1], clouds[:1], dilate_px=0)  # one view: the cylinder across the box
    assert one.sum() * math.prod(spec.spacing) == pytest.approx(math.pi * r * r * 3.0, rel=0.03)


def test_sphere_packing_puts_the_first_ball_at_a_spheres_centre():
    n, c, rad = 41, 20, 12.0
    idx = np.indices((n, n, n))
    mask = ((idx - c) ** 2).sum(0) <= rad * rad
    balls = pack_spheres(mask, max_balls=8, coverage=0.97, min_radius_voxels=1.5)
    i, j, k, r0 = balls[0]
    assert (i, j, k) == (c, c, c) and rad < r0 <= rad + 1.0  # the distance to the nearest voxel outside
    assert all(b[3] <= r0 for b in balls) and len(balls) <= 8
    assert pack_spheres(np.zeros((5, 5, 5), bool)) == []


def test_hull_balls_keep_the_amount_of_cloud_and_lie_in_the_hull():
    """Two balls side by side along view 0's line of sight, two views 90 deg apart: the hull start
    keeps the single-view start's integrated density, puts its balls inside both views' cloud
    masks, and spreads them along view 0's line of sight, where the single-view start is flat."""
    sd = random_cloud_scene(0, n_balls=1, size=32, resolution=20)
    sd["density"]["metaballs"] = [dict(centre=[0.0, -0.35, 1.55], radius=0.4, density=0.5),
                                  dict(centre=[0.0, 0.35, 1.55], radius=0.4, density=0.5)]
    sd["camera"] = orbit_cameras(2, size=32, span_deg=90.0, start_deg=-45.0)
    views = render_scene_views(sd)
    opts = FitOptions()
    models = [build_model(t, opts)[0] for t in views]
    model, base, _ = build_model(views[0], opts)
    pairs = list(zip(views, models, strict=True))
    flat, _, info_flat = initial_state(views[0], model, base, FitOptions(init_views="first"), pairs)
    hull, _, info = initial_state(views[0], model, base, opts, pairs)
    assert "hull" not in info_flat and info["hull"]["balls"] == hull.num_balls > flat.num_balls
    amount = integrated_density(hull.centres, hull.radii, hull.densities)
    assert amount == pytest.approx(integrated_density(flat.centres, flat.radii, flat.densities), rel=1e-6)
    for m, t in zip(models, views, strict=True):  # every centre on a cloud pixel of every view
        xy = m.camera.project(hull.centres.to(m.camera.position.dtype)).floor().long()
        assert bool(torch.as_tensor(t.cloud)[xy[:, 1], xy[:, 0]].all())
    _, _, fwd = models[0].camera.basis()
    def depth_span(s):  # km along view 0's axis between the nearest and the farthest centre
        z = (s.centres.to(fwd.dtype) * fwd).sum(-1)
        return float(z.max() - z.min())

    assert depth_span(flat) < 1e-9 and depth_span(hull) > 0.4  # the two true balls' centres are 0.7 km apart


def test_an_empty_hull_falls_back_to_the_single_view_start():
    """Masks that no 3-D cloud explains (view 1 sees no cloud pixel) leave the hull empty: the
    single-view start is used and the report says why."""
    cams = [_camera([100.0, 0.0, 0.0], [0.0, 0.0, 1.0]), _camera([0.0, 100.0, 0.0], [0.0, 0.0, 1.0])]
    clouds = [_sphere_mask(cams[0], 1.0), np.zeros((96, 96), bool)]
    start = (torch.tensor([[0.0, 0.0, 0.0]], dtype=torch.float64), torch.tensor([1.0], dtype=torch.float64),
             torch.tensor([1.0], dtype=torch.float64))
    c, r, d, info = hull_balls(cams, clouds, start)
    assert c.shape == (0, 3) and "no sphere" in info["reason"] and info["hull_voxels"] == 0
