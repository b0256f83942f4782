"""float64 gradcheck through the whole render (voxelise -> sun sweep -> march -> composite) on a
tiny scene, for every parameter the fitter frees."""

import pytest
import torch

from forward.camera import PinholeCamera
from forward.grid import DensityGrid
from forward.lights import ConstantSky, Medium, Sun
from forward.metaballs import grid_spec_for_metaballs, voxelize_metaballs
from forward.render import RenderSettings, render

D = torch.float64


def _scene():
    c = torch.tensor([[0.0, 0.0, 0.0], [0.25, 0.1, 0.1], [-0.2, -0.1, 0.15]], dtype=D)
    r = torch.tensor([0.35, 0.25, 0.2], dtype=D)
    d = torch.tensor([1.0, 0.8, 0.6], dtype=D)
    spec = grid_spec_for_metaballs(c, r, 8)  # fixed during the check, as in a fit iteration
    cam = PinholeCamera(torch.tensor([0.1, -2.0, 0.2], dtype=D), torch.zeros(3, dtype=D), torch.tensor([0.0, 0.0, 1.0], dtype=D),
                        30.0, 5, 4)
    return c, r, d, spec, cam


def _image(c, r, d, spec, cam, ext, albedo, g, sun_dir, ms="none"):
    grid = DensityGrid(voxelize_metaballs(c, r, d, spec), spec)
    med = Medium(ext, albedo, g, "cornette_shanks", 0.05)
    sun = Sun(sun_dir, torch.tensor([1.0, 0.9, 0.8], dtype=D))
    sky = ConstantSky(torch.tensor([0.05, 0.07, 0.1], dtype=D))
    return render(grid, med, sun, sky, cam, RenderSettings(step_voxels=0.7, multiple_scattering=ms)).radiance


def test_gradcheck_whole_render():
    c, r, d, spec, cam = _scene()
    inputs = (
        c.clone().requires_grad_(),
        r.clone().requires_grad_(),
        d.clone().requires_grad_(),
        torch.tensor(6.0, dtype=D, requires_grad=True),
        torch.tensor(0.95, dtype=D, requires_grad=True),
        torch.tensor(0.7, dtype=D, requires_grad=True),
        torch.tensor([0.4, -0.5, 0.77], dtype=D, requires_grad=True),
    )

    def fn(c, r, d, ext, albedo, g, sun_dir):
        return _image(c, r, d, spec, cam, ext, albedo, g, sun_dir / sun_dir.norm())

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-7, rtol=1e-4)


@pytest.mark.parametrize("method", ["reference_pattern", "diffusion", "reference_pattern+diffusion"])
def test_gradcheck_multiple_scattering(method):
    c, r, d, spec, cam = _scene()
    settings = RenderSettings(step_voxels=0.7, multiple_scattering=method, pattern_size=5, pattern_ratio=0.9,
                              ms_downsample=1)
    inputs = (
        c.clone().requires_grad_(),
        torch.tensor(6.0, dtype=D, requires_grad=True),
        torch.tensor(0.95, dtype=D, requires_grad=True),
        torch.tensor(0.7, dtype=D, requires_grad=True),
        torch.tensor([0.4, -0.5, 0.77], dtype=D, requires_grad=True),
    )

    def fn(c, ext, albedo, g, sun_dir):
        grid = DensityGrid(voxelize_metaballs(c, r, d, spec), spec)
        med = Medium(ext, albedo, g, "cornette_shanks", 0.05)
        sun = Sun(sun_dir / sun_dir.norm(), torch.ones(3, dtype=D))
        out = render(grid, med, sun, ConstantSky(torch.zeros(3, dtype=D)), cam, settings)
        return sum(v for k, v in out.components.items() if k.startswith("sun_") and k != "sun_single")

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-7, rtol=1e-3)
