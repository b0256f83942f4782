"""Sky elements and eq. 7 (forward/sky_light.py)."""

from __future__ import annotations

import math

import pytest
import torch

from forward.atmosphere import Atmosphere, AtmosphereSky
from forward.grid import GridSpec
from forward.lights import ConstantSky
from forward.phase import PHASE_MODELS
from forward.sky_light import (
    as_radiance_function,
    cube_map_quadrature,
    element_intensities,
    element_transmittances,
    sky_elements,
    sky_first_order_source,
)
from forward.transmittance import sun_transmittance

F64 = torch.float64


def random_dirs(n, seed=0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=dtype)
    return d / d.norm(dim=-1, keepdim=True)


@pytest.mark.parametrize("K", [6, 14, 18, 26])
def test_solid_angles_sum_to_4pi(K):
    el = sky_elements(K, dtype=F64)
    assert el.count == K and el.directions.shape == (K, 3)
    assert torch.allclose(el.directions.norm(dim=-1), torch.ones(K, dtype=F64))
    assert el.solid_angles.sum().item() == pytest.approx(4 * math.pi, abs=1e-10)
    assert (el.solid_angles > 0).all()
    if K == 6:
        assert torch.allclose(el.solid_angles, torch.full((6,), 4 * math.pi / 6, dtype=F64), atol=1e-12)
    # symmetry: the 6 axis elements are equal to each other
    assert torch.allclose(el.solid_angles[:6], el.solid_angles[0].expand(6), rtol=1e-9)
    with_sun = sky_elements(K, sun_direction=torch.tensor([0.3, -0.2, 0.6]), sun_cone_deg=12.0, dtype=F64)
    assert with_sun.count == K + 1
    assert with_sun.solid_angles.sum().item() == pytest.approx(4 * math.pi, abs=1e-10)
    cone = 2 * math.pi * (1 - math.cos(math.radians(12.0)))
    assert with_sun.solid_angles[-1].item() == pytest.approx(cone, rel=0.03)


def test_cube_map_quadrature_exact_solid_angles():
    d, w = cube_map_quadrature(7, F64)
    assert d.shape == (6 * 49, 3)
    assert w.sum().item() == pytest.approx(4 * math.pi, abs=1e-12)
    # the integral of z^2 over the sphere is 4 pi / 3 (quadrature converges)
    d, w = cube_map_quadrature(64, F64)
    assert (w * d[:, 2] ** 2).sum().item() == pytest.approx(4 * math.pi / 3, rel=1e-3)


@pytest.mark.parametrize("K", [6, 26])
@pytest.mark.parametrize("model", PHASE_MODELS)
def test_constant_sky_elements_sum_to_L(K, model):
    """No cloud (t = 1), uniform sky L: sum_l I_l = L exactly for any phase function and view."""
    L = torch.tensor([0.3, 0.5, 0.9], dtype=F64)
    el = sky_elements(K, sun_direction=torch.tensor([0.5, 0.1, 0.4]) if K == 26 else None, dtype=F64)
    views = random_dirs(7)
    for g in (0.0, 0.5, 0.85, 0.95):
        I = element_intensities(views, ConstantSky(radiance=L), el, g=g, phase_model=model, rayleigh_fraction=0.05,
                                quadrature_size=8)
        assert I.shape == (7, el.count, 3)
        assert torch.allclose(I.sum(-2), L.expand(7, 3), atol=1e-12)
        assert (I >= 0).all()
        J = sky_first_order_source(torch.ones(el.count, 7, dtype=F64), I, 0.9)
        assert torch.allclose(J, 0.9 * L.expand(7, 3), atol=1e-12)


def test_forward_peaked_phase_weights_the_element_in_view():
    el = sky_elements(6, dtype=F64)
    I = element_intensities(torch.tensor([[0.0, 0.0, 1.0]], dtype=F64), ConstantSky(radiance=torch.ones(3, dtype=F64)),
                            el, g=0.85, quadrature_size=16)[0, :, 0]
    # looking up (+z): the light that reaches the eye mostly comes from the +z element
    assert I.argmax().item() == 4 and I[4] > 0.8 and I[5] < 0.02


def test_constant_sky_with_ground_radiance_isotropic():
    up = torch.tensor([0.2, 0.4, 0.8], dtype=F64)
    down = torch.tensor([0.1, 0.1, 0.05], dtype=F64)
    el = sky_elements(26, dtype=F64)
    I = element_intensities(random_dirs(5), ConstantSky(radiance=up, ground_radiance=down), el,
                            phase_model="isotropic", rayleigh_fraction=0.0, quadrature_size=8, cap_deg=0.0)
    assert torch.allclose(I.sum(-2), (0.5 * (up + down)).expand(5, 3), atol=1e-12)


def test_uniform_sky_limit_reproduces_constant_sky():
    """A sky function that happens to be uniform gives exactly what ConstantSky gives, and an
    AtmosphereSky-like object (radiance method) is accepted the same way."""
    L = torch.tensor([0.01, 0.02, 0.04], dtype=F64)

    class Uniform:
        def radiance(self, d):
            return L.expand(*d.shape[:-1], 3)

    el = sky_elements(14, dtype=F64)
    views = random_dirs(4, seed=3)
    a = element_intensities(views, ConstantSky(radiance=L), el, quadrature_size=10)
    b = element_intensities(views, lambda d: L.expand(*d.shape[:-1], 3), el, quadrature_size=10)
    c = element_intensities(views, Uniform(), el, quadrature_size=10)
    assert torch.allclose(a, b, atol=0, rtol=0) and torch.allclose(a, c, atol=0, rtol=0)
    with pytest.raises(TypeError):
        as_radiance_function(3.0)


def test_element_intensities_converge_with_quadrature():
    atm = Atmosphere(ms_lut_size=(8, 16), irradiance_lut_size=16)
    sky = AtmosphereSky(torch.tensor([0.6, 0.2, 0.3]), altitude_km=1.0, atmosphere=atm, lut_size=(32, 32))
    el = sky_elements(26)
    views = random_dirs(6, seed=5, dtype=torch.float32)
    fine = element_intensities(views, sky, el, g=0.85, quadrature_size=64, cap_size=(32, 48), sun_cap_size=(24, 48))
    coarse = element_intensities(views, sky, el, g=0.85)  # defaults
    no_caps = element_intensities(views, sky, el, g=0.85, quadrature_size=24, cap_deg=0.0, sun_cap_deg=0.0)
    err = ((coarse.sum(-2) - fine.sum(-2)).abs() / fine.sum(-2)).max()
    err_plain = ((no_caps.sum(-2) - fine.sum(-2)).abs() / fine.sum(-2)).max()
    assert err < 0.04 and err < err_plain, (err, err_plain)
    assert (fine >= 0).all() and torch.isfinite(fine).all()


def test_element_transmittances_exact_along_axes_and_diagonals():
    spec = GridSpec((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (8, 8, 8))
    sigma = 2.0
    ext = torch.full((8, 8, 8), sigma, dtype=F64)
    el = sky_elements(26, dtype=F64)
    t = element_transmittances(ext, spec, el)
    assert t.shape == (26, 8, 8, 8)
    c = spec.voxel_centres(dtype=F64)
    for k in range(26):
        d = el.directions[k]
        # distance from each voxel centre to the box boundary along d
        with torch.no_grad():
            lim = torch.where(d > 0, (1.0 - c) / d.clamp(min=1e-12), torch.where(d < 0, -c / d.clamp(max=-1e-12),
                                                                                   torch.full_like(c, 1e9)))
            dist = lim.min(-1).values
        assert torch.allclose(t[k], torch.exp(-sigma * dist), rtol=1e-9), k
    empty = element_transmittances(torch.zeros(8, 8, 8, dtype=F64), spec, el)
    assert torch.equal(empty, torch.ones(26, 8, 8, 8, dtype=F64))


def test_sun_element_uses_sun_transmittance():
    spec = GridSpec((0.0, 0.0, 0.0), (1.0, 1.0, 0.5), (8, 8, 4))
    ext = torch.rand(8, 8, 4, generator=torch.Generator().manual_seed(1), dtype=F64) * 3
    sun = torch.tensor([0.4, 0.3, 0.8], dtype=F64)
    sun = sun / sun.norm()
    el = sky_elements(6, sun_direction=sun, dtype=F64)
    t = element_transmittances(ext, spec, el)
    assert t.shape == (7, 8, 8, 4)
    assert torch.allclose(t[-1], sun_transmittance(ext, spec, sun))


def test_first_order_source_broadcasting_and_gradient():
    K, R, S = 6, 3, 5
    t = torch.rand(K, R, S, dtype=F64)
    I = torch.rand(R, 1, K, 3, dtype=F64)
    J = sky_first_order_source(t, I, torch.tensor(0.8, dtype=F64))
    assert J.shape == (R, S, 3)
    ref = 0.8 * torch.einsum("krs,rkc->rsc", t, I[:, 0])
    assert torch.allclose(J, ref)


def test_gradcheck_intensities_wrt_sun_and_g():
    atm = Atmosphere(num_wavelengths=4, transmittance_lut_size=(16, 32), transmittance_steps=32, ms_lut_size=(6, 8),
                     ms_directions=16, ms_samples=6, irradiance_lut_size=8, irradiance_quadrature=(3, 4),
                     irradiance_samples=6, view_samples=8)
    el = sky_elements(6, dtype=F64)
    views = random_dirs(2, seed=2)

    def f(sun_el, g):
        e = torch.deg2rad(sun_el)
        s = torch.stack((torch.cos(e) * 0.8, torch.cos(e) * 0.6, torch.sin(e)))
        sky = AtmosphereSky(s, altitude_km=1.0, atmosphere=atm, lut_size=(8, 8))
        return element_intensities(views, sky, el, g=g, quadrature_size=3, cap_size=(4, 6), sun_cap_size=(3, 6))

    sun_el = torch.tensor(14.3, dtype=F64, requires_grad=True)
    g = torch.tensor(0.7, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(f, (sun_el, g), eps=1e-6, atol=1e-8, rtol=1e-4)


def test_unsupported_K():
    with pytest.raises(ValueError):
        sky_elements(10)


def test_sky_light_uses_each_pixels_view_direction():
    """The element intensities (phase function towards the eye) follow each pixel's ray: a pixel
    near the edge of a 60 deg image gets the first-order sky light of a narrow camera looking along
    that pixel's ray (within the interpolation between 9 x 9 view nodes, 7.5 deg apart here: measured
    +2.7 %), while the paper's central-ray intensities (sky_view_grid = 1) are 20 % off there."""
    from forward.camera import PinholeCamera
    from forward.grid import DensityGrid, GridSpec
    from forward.lights import ConstantSky, Medium, Sun
    from forward.render import RenderSettings, render

    n = 20
    spec = GridSpec((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0), (n, n, n))
    c = spec.voxel_centres(dtype=torch.float64)
    r2 = ((c - torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)) ** 2).sum(-1)
    grid = DensityGrid((1 - r2 / 0.8).clamp_min(0) ** 2, spec)
    med = Medium(8.0, 0.99, 0.85, "henyey_greenstein", 0.0)
    dark = Sun(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
    sky = ConstantSky(torch.tensor([0.2, 0.3, 0.5], dtype=torch.float64))
    pos = torch.tensor([0.0, -2.5, 1.0], dtype=torch.float64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    wide = PinholeCamera(pos, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), up, 60.0, 17, 17)
    _, dirs = wide.generate_rays()
    i, j = 9, 5  # a cloud pixel ~11 deg off axis, between view nodes (every 2nd pixel here)
    narrow = PinholeCamera(pos, pos + dirs[i, j].to(torch.float64), up, 1.0, 3, 3)
    ref = float(render(grid, med, dark, sky, narrow, RenderSettings(sky_elements=26)).components["sky_light"][1, 1, 2])
    per_pixel = render(grid, med, dark, sky, wide, RenderSettings(sky_elements=26, sky_view_grid=9))
    central = render(grid, med, dark, sky, wide, RenderSettings(sky_elements=26, sky_view_grid=1))
    assert float(per_pixel.alpha[i, j]) > 0.5
    a, b = float(per_pixel.components["sky_light"][i, j, 2]), float(central.components["sky_light"][i, j, 2])
    assert a == pytest.approx(ref, rel=0.035), (a, ref)
    assert abs(b / ref - 1) > 0.15, (b, ref)
