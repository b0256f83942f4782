"""World and image conventions: +z up, pixel (0,0) top-left, image y down, sun direction points
towards the sun (light travels along its negative)."""

import torch

from forward.camera import PinholeCamera
from forward.grid import DensityGrid, GridSpec
from forward.lights import ConstantSky, Medium, Sun, angles_from_direction, direction_from_angles
from forward.metaballs import grid_spec_for_metaballs, voxelize_metaballs
from forward.render import render
from forward.transmittance import optical_depth_towards

D = torch.float64


def _cam(w=32, h=24):
    # looking along +y from -y: world +x is image right, world +z is image up
    return PinholeCamera(torch.tensor([0.0, -5.0, 0.0], dtype=D), torch.zeros(3, dtype=D), torch.tensor([0.0, 0.0, 1.0], dtype=D),
                         30.0, w, h)


def test_pixel_origin_top_left_and_y_down():
    cam = _cam()
    _, d = cam.generate_rays()
    assert d[0, 0, 2] > 0 and d[0, 0, 0] < 0  # top-left pixel looks up and left
    assert d[-1, -1, 2] < 0 and d[-1, -1, 0] > 0
    px = cam.project(torch.tensor([[0.5, 0.0, 0.5]], dtype=D))[0]
    assert px[0] > cam.width / 2 and px[1] < cam.height / 2  # up-right point -> right, upper half


def test_ball_above_and_right_appears_top_right():
    c = torch.tensor([[0.6, 0.0, 0.5]], dtype=D)
    r = torch.tensor([0.3], dtype=D)
    spec = grid_spec_for_metaballs(c, r, 16)
    grid = DensityGrid(voxelize_metaballs(c, r, torch.ones(1, dtype=D), spec), spec)
    res = render(grid, Medium(30.0), Sun(torch.tensor([0, 0, 1.0], dtype=D), torch.ones(3, dtype=D)),
                 ConstantSky(torch.zeros(3, dtype=D)), _cam())
    a = res.alpha
    ys, xs = torch.nonzero(a > 0.5, as_tuple=True)
    assert float(xs.double().mean()) > 16 and float(ys.double().mean()) < 12


def test_sun_direction_points_towards_the_sun():
    spec = GridSpec((0, 0, 0), (1, 1, 1), (8, 8, 8))
    sigma = torch.ones(8, 8, 8, dtype=D)
    tau = optical_depth_towards(sigma, spec, direction_from_angles(90.0, 0.0).to(D))  # sun overhead
    assert float(tau[:, :, -1].max()) < float(tau[:, :, 0].min())  # top voxels are lit
    el, az = angles_from_direction(direction_from_angles(30.0, 120.0))
    assert abs(el - 30) < 1e-5 and abs(az - 120) < 1e-5
    d = direction_from_angles(0.0, 90.0)
    assert torch.allclose(d, torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)  # azimuth ccw from +x to +y
