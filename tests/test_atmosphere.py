"""Atmosphere (forward/atmosphere.py), colour (forward/colour.py) and the sky export."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from forward import colour
from forward.atmosphere import Atmosphere, AtmosphereSky, aerial_perspective, default_atmosphere, sky_radiance, sun_irradiance_at

F64 = torch.float64
F32 = torch.float32


def unit(el_deg, az_deg, dtype=F32):
    """Direction towards (elevation, azimuth) degrees; differentiable in float64 tensors."""
    el = torch.deg2rad(torch.as_tensor(el_deg, dtype=dtype))
    az = torch.deg2rad(torch.as_tensor(az_deg, dtype=dtype))
    return torch.stack((torch.cos(el) * torch.cos(az), torch.cos(el) * torch.sin(az), torch.sin(el)), -1)


@pytest.fixture(scope="module")
def atm() -> Atmosphere:
    """The default atmosphere, float32 (its tables are shared with cloudfit.sky_export)."""
    return default_atmosphere()


def small_atmosphere(**kw) -> Atmosphere:
    """Coarse numerics for gradient checks (the physics is the default's)."""
    base = dict(num_wavelengths=4, transmittance_lut_size=(16, 32), transmittance_steps=32, ms_lut_size=(6, 8),
                ms_directions=16, ms_samples=6, irradiance_lut_size=8, irradiance_quadrature=(3, 4),
                irradiance_samples=6, view_samples=8)
    base.update(kw)
    return Atmosphere(**base)


SKY_DIRS = torch.stack([unit(90, 0), unit(45, 30), unit(10, 180), unit(2, 0), unit(0.5, 90),
                        unit(-0.5, 0), unit(-20, 120), unit(-90, 0)])


# ----------------------------------------------------------------------------- colour
def test_toa_sun_has_unit_luminance_and_rgb_matches_spectrum():
    rgb = colour.sun_rgb_toa(F64)
    assert colour.luminance(rgb).item() == pytest.approx(1.0, abs=2e-4)
    lam = torch.arange(380.0, 780.5, 1.0, dtype=F64)
    direct = colour.spectrum_to_rgb(colour.solar_irradiance_toa(lam, F64), lam)
    assert torch.allclose(direct, rgb, rtol=3e-3)
    # the sun is slightly warmer than D65 (R > G > B) but close to white
    assert rgb[0] > rgb[1] > rgb[2] > 0.9


def test_cmf_fit_error_and_weights_sum():
    err = colour.cmf_fit_error()
    assert (err < torch.tensor([0.02, 0.01, 0.03], dtype=F64)).all()
    for n in (4, 16):
        w = colour.solar_band_rgb_weights(n, F64)
        assert torch.allclose(w.sum(0), colour.sun_rgb_toa(F64), atol=1e-10)
        assert torch.allclose(colour.solar_node_rgb_weights(n, F64).sum(0), colour.sun_rgb_toa(F64), atol=1e-10)


def test_desaturate_to_gamut_keeps_luminance():
    rgb = torch.tensor([[0.1, 0.02, -0.003], [0.2, 0.3, 0.4]], dtype=F64)
    out = colour.desaturate_to_gamut(rgb)
    assert (out >= -1e-15).all()
    assert torch.allclose(colour.luminance(out), colour.luminance(rgb))
    assert torch.equal(out[1], rgb[1])


# ----------------------------------------------------------------------------- constants
def test_vertical_optical_depths_match_closed_form(atm):
    col = Atmosphere().column_densities(0.0, torch.tensor(1.0, dtype=F64))
    top = atm.atmosphere_height_km
    lam = torch.tensor([550.0], dtype=F64)
    tau_r = atm.rayleigh_scattering(lam) * col[0]
    tau_m = atm.mie_extinction(lam) * col[1]
    beta_r = 1.24062e-3 / 0.55 ** 4  # km^-1 at 550 nm
    closed_r = beta_r * 8.0 * (1 - math.exp(-top / 8.0))
    closed_m = 4.44e-3 * 1.2 * (1 - math.exp(-top / 1.2))
    assert tau_r.item() == pytest.approx(closed_r, rel=1e-5)
    assert tau_m.item() == pytest.approx(closed_m, rel=1e-5)
    # beta0 * H itself (the 60 km top cuts off only exp(-7.5) of the Rayleigh column)
    assert tau_r.item() == pytest.approx(beta_r * 8.0, rel=6e-4)
    assert tau_r.item() == pytest.approx(0.1084, abs=2e-4)
    # ozone: the tent profile holds the 300 DU column (integral = half width = 15 km)
    assert col[2].item() == pytest.approx(15.0, rel=1e-4)
    # and the spectral transmittance agrees with the columns (no ozone: Rayleigh + Mie only)
    a = Atmosphere(ozone=False)
    t = a.transmittance_to_space(0.0, torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    lam = a.wavelengths(F64)
    expect = torch.exp(-(a.rayleigh_scattering(lam) * col[0] + a.mie_extinction(lam) * col[1]))
    assert torch.allclose(t, expect, rtol=1e-6)
    assert (t[1:] > t[:-1]).all()  # red passes more than blue
    assert a.transmittance_to_space(0.0, torch.tensor([0.0, 0.6, -0.8], dtype=F64)).abs().max() == 0


# ----------------------------------------------------------------------------- sky and sun
@pytest.mark.parametrize("elev", [-10, -6, -4, -2, 0, 2, 5, 10, 30, 60, 90])
def test_sky_and_sun_spectra_positive_and_finite(atm, elev):
    s = unit(elev, 20.0)
    spec = atm.sky_radiance(SKY_DIRS, s, 1.0, spectral=True)
    assert spec.shape == (SKY_DIRS.shape[0], atm.num_wavelengths)
    assert torch.isfinite(spec).all() and (spec > 0).all()
    rgb = atm.sky_radiance(SKY_DIRS, s, 1.0)
    assert torch.isfinite(rgb).all() and (rgb >= 0).all() and (colour.luminance(rgb) > 0).all()
    sun = atm.sun_irradiance_at(1.0, s, spectral=True)
    assert torch.isfinite(sun).all() and (sun >= 0).all()
    if elev >= 0:
        assert (sun > 0).all()
    else:
        assert (sun == 0).all()  # below the cloud's horizon (1 km: dip 1.0 deg, disc 0.27 deg)


def test_zenith_blue_at_noon(atm):
    # (not 90: then the zenith *is* the sun and its white aerosol glow)
    for elev in (70.0, 60.0, 45.0, 30.0):
        z = sky_radiance(torch.tensor([0.0, 0.0, 1.0]), unit(elev, 0.0), 0.0, atmosphere=atm)
        assert z[2] > z[1] > z[0] > 0
        assert z[2] / z[0] > 2.5


def test_sun_reddens_monotonically_as_it_sets(atm):
    elevs = [90, 60, 40, 20, 10, 6, 4, 3, 2, 1.5, 1]
    rgb = torch.stack([sun_irradiance_at(0.0, unit(e, 0.0), atmosphere=atm) for e in elevs])
    rg = rgb[:, 0] / rgb[:, 1]
    bg = rgb[:, 2] / rgb[:, 1]
    y = colour.luminance(rgb)
    assert (rg[1:] > rg[:-1]).all(), rg
    assert (bg[1:] <= bg[:-1]).all(), bg  # blue reaches 0 (out of gamut, desaturated) below ~1.5 deg
    assert (y[1:] < y[:-1]).all()
    # the colour itself before gamut mapping: chromaticity x grows strictly, y of the locus too
    ones = torch.ones(atm.num_wavelengths)
    raw = torch.stack([atm.to_rgb(atm.sun_irradiance_at(0.0, unit(e, 0.0), spectral=True) / atm.to_spectral(ones))
                       for e in elevs])
    x = colour.chromaticity_xy(raw)[:, 0]
    assert (x[1:] > x[:-1]).all(), x
    assert y[0] < 1.0 and y[0] > 0.8  # noon: ~85 % of the TOA sun


def test_twilight_not_black(atm):
    for elev in (-2.0, -6.0, -10.0):
        s = unit(elev, 0.0)
        z = atm.sky_radiance(torch.tensor([0.0, 0.0, 1.0]), s, 0.0)
        towards = atm.sky_radiance(unit(3.0, 0.0), s, 0.0)
        away = atm.sky_radiance(unit(3.0, 180.0), s, 0.0)
        assert colour.luminance(z) > 0
        assert colour.luminance(towards) > colour.luminance(away) > 0
    noon = colour.luminance(atm.sky_radiance(torch.tensor([0.0, 0.0, 1.0]), unit(60.0, 0.0), 0.0))
    civil = colour.luminance(atm.sky_radiance(torch.tensor([0.0, 0.0, 1.0]), unit(-6.0, 0.0), 0.0))
    assert 1e-5 < civil / noon < 1e-2


def test_ground_is_lambertian_reflection_of_sun_and_sky(atm):
    """Looking straight down from the ground itself: albedo / pi (E_sun mu + E_sky), with E_sky
    checked against a direct hemisphere integral of the model's own sky."""
    a = 0.3
    elev = 25.0
    s = unit(elev, 0.0)
    down = atm.sky_radiance(torch.tensor([0.0, 0.0, -1.0]), s, 0.0, ground_albedo=a)
    e_sun = atm.sun_irradiance_at(0.0, s) * math.sin(math.radians(elev))
    e_sky_model = down * math.pi / a - e_sun
    # direct integral of the sky over the upper hemisphere (cos-weighted), same albedo
    n_t, n_p = 24, 48
    mu = (torch.arange(n_t) + 0.5) / n_t
    phi = (torch.arange(n_p) + 0.5) / n_p * 2 * math.pi
    M, P = torch.meshgrid(mu, phi, indexing="ij")
    st = torch.sqrt(1 - M * M)
    dirs = torch.stack((st * torch.cos(P), st * torch.sin(P), M), -1)
    L = atm.sky_radiance(dirs, s, 0.0, ground_albedo=a)
    e_sky = (L * M[..., None]).sum((0, 1)) * (1.0 / n_t) * (2 * math.pi / n_p)
    assert torch.allclose(e_sky_model, e_sky, rtol=0.04), (e_sky_model, e_sky)
    # more albedo, brighter ground
    assert (atm.sky_radiance(torch.tensor([0.0, 0.0, -1.0]), s, 0.0, ground_albedo=0.6) > down).all()


def test_float32_default_and_float64_on_request(atm):
    r32 = atm.sky_radiance(SKY_DIRS, unit(30.0, 0.0), 0.5)
    assert r32.dtype == torch.float32
    a64 = Atmosphere(ms_lut_size=(8, 16), irradiance_lut_size=16)
    a32 = Atmosphere(ms_lut_size=(8, 16), irradiance_lut_size=16)
    r64 = a64.sky_radiance(SKY_DIRS.double(), unit(30.0, 0.0, F64), 0.5)
    assert r64.dtype == F64
    assert torch.allclose(a32.sky_radiance(SKY_DIRS, unit(30.0, 0.0), 0.5).double(), r64, rtol=2e-3, atol=1e-7)


def test_precomputed_sky_matches_direct(atm):
    s = unit(12.0, 40.0)
    sky = AtmosphereSky(s, altitude_km=1.0, atmosphere=atm)
    g = torch.Generator().manual_seed(0)
    d = torch.randn(1500, 3, generator=g)
    d = d / d.norm(dim=-1, keepdim=True)
    d = d[(torch.rad2deg(torch.asin(d[:, 2])) + 1.0).abs() > 1.0]  # away from the horizon at 1 km (dip 1.0 deg)
    ref = atm.sky_radiance(d, s, 1.0)
    lut = sky.radiance(d)
    rel = ((lut - ref).abs() / colour.luminance(ref)[:, None]).max(-1).values
    assert rel.median() < 0.005 and torch.quantile(rel, 0.99) < 0.03, (rel.median(), rel.max())
    assert torch.allclose(sky.sun_irradiance(), atm.sun_irradiance_at(1.0, s))
    sun = sky.sun()
    assert torch.equal(sun.irradiance, sky.sun_irradiance())


def test_aerial_perspective_blue_at_noon_red_at_sunset(atm):
    for elev, az_view, bluer in ((60.0, 90.0, True), (2.0, 0.0, False)):
        s = unit(elev, 0.0)
        view = unit(0.5, az_view)
        t0, s0 = aerial_perspective(1.0, view, 0.0, s, atmosphere=atm)
        assert torch.allclose(t0, torch.ones(3)) and torch.allclose(s0, torch.zeros(3))
        grey = torch.ones(3) * colour.luminance(atm.sky_radiance(view, s, 1.0))  # a grey cloud
        prev = None
        for dist in (5.0, 20.0, 50.0):
            t, ins = aerial_perspective(1.0, view, dist, s, atmosphere=atm)
            assert (t < 1).all() and (t[2] < t[1] < t[0])  # blue is extinguished first
            obs = t * grey + ins
            br = (obs[2] / obs[0]).item()
            if prev is not None:
                assert (br > prev) if bluer else (br < prev)
            prev = br
        assert (prev > 1.0) if bluer else (prev < 0.5)


def test_aerial_perspective_bound_to_sky(atm):
    s = unit(20.0, 0.0)
    sky = AtmosphereSky(s, altitude_km=1.0, atmosphere=atm, lut_size=(16, 16))
    d = torch.stack([unit(5, 0), unit(-3, 90)])
    t, ins = sky.aerial_perspective(torch.tensor([0.0, 0.0, 1.0]), d, torch.tensor([10.0, 3.0]))
    t2, ins2 = atm.aerial_perspective(1.0, d, torch.tensor([10.0, 3.0]), s)
    assert torch.allclose(t, t2) and torch.allclose(ins, ins2)
    assert t.shape == (2, 3) and ins.shape == (2, 3)


# ----------------------------------------------------------------------------- gradients
def test_gradcheck_sky_radiance_sun_direction_and_albedo():
    a = small_atmosphere()
    dirs = torch.stack([unit(80, 10, F64), unit(15, 200, F64), unit(3, 25, F64), unit(-15, 60, F64)])

    def f(el, az, alb):
        return a.sky_radiance(dirs, unit(el, az, F64), 0.5, ground_albedo=alb)

    el = torch.tensor(17.3, dtype=F64, requires_grad=True)
    az = torch.tensor(31.7, dtype=F64, requires_grad=True)
    alb = torch.tensor([0.11, 0.2, 0.27, 0.35], dtype=F64, requires_grad=True)  # spectral albedo
    assert torch.autograd.gradcheck(f, (el, az, alb), eps=1e-6, atol=1e-7, rtol=1e-4)


def test_gradcheck_precomputed_sky_and_sun():
    a = small_atmosphere()
    dirs = torch.stack([unit(70, 10, F64), unit(12, 200, F64), unit(4, 25, F64), unit(-25, 60, F64)])

    def f(el, az, alb):
        sky = AtmosphereSky(unit(el, az, F64), altitude_km=0.5, ground_albedo=alb, atmosphere=a, lut_size=(8, 8))
        return torch.cat((sky.radiance(dirs).reshape(-1), sky.sun_irradiance()))

    el = torch.tensor(9.3, dtype=F64, requires_grad=True)
    az = torch.tensor(-21.7, dtype=F64, requires_grad=True)
    alb = torch.tensor(0.17, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(f, (el, az, alb), eps=1e-6, atol=1e-7, rtol=1e-4)


def test_gradcheck_sun_and_aerial_perspective():
    a = small_atmosphere()
    view = torch.stack([unit(3, 10, F64), unit(-2, 100, F64)])

    def f(el, az):
        s = unit(el, az, F64)
        t, ins = a.aerial_perspective(1.2, view, torch.tensor([7.0, 20.0], dtype=F64), s)
        return torch.cat((a.sun_irradiance_at(1.2, s), t.reshape(-1), ins.reshape(-1)))

    el = torch.tensor(4.1, dtype=F64, requires_grad=True)
    az = torch.tensor(12.5, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(f, (el, az), eps=1e-6, atol=1e-7, rtol=1e-4)


# ----------------------------------------------------------------------------- export
def test_export_sky_convention(tmp_path):
    from cloudfit.imageio import read_exr
    from cloudfit.sky_export import equirect_directions, equirect_pixel, export_sky

    d = equirect_directions(8, 4)
    # left edge: azimuth 180 (-x); centre: +x; azimuth decreases to the right; zenith at the top.
    # Pixel (row 0, column 0) has u = 1/16, v = 1/8: azimuth 180 - 22.5 = 157.5 deg, elevation
    # 90 - 22.5 = 67.5 deg; row 1 of column 0: elevation 22.5 deg (values written out by hand)
    # (cos 67.5 cos 157.5, cos 67.5 sin 157.5, sin 67.5) and (cos 22.5 cos 157.5, cos 22.5 sin 157.5, sin 22.5)
    np.testing.assert_allclose(d[0, 0].numpy(), [-0.3535534, 0.1464466, 0.9238795], atol=1e-6)
    np.testing.assert_allclose(d[1, 0].numpy(), [-0.8535534, 0.3535534, 0.3826834], atol=1e-6)
    # every pixel: unit length and equirect_pixel maps its direction back to the pixel's centre
    np.testing.assert_allclose(d.norm(dim=-1).numpy(), 1.0, atol=1e-6)
    for j in range(4):
        for i in range(8):
            assert equirect_pixel(d[j, i].numpy(), 8, 4) == pytest.approx((i + 0.5, j + 0.5), abs=1e-5)
    assert d[1, 0, 0] < 0 and d[1, 3, 1] > 0 and d[1, 4, 1] < 0 and d[1, 4, 0] > 0
    x, y = equirect_pixel([1.0, 0.0, 0.0], 1024, 512)
    assert x == pytest.approx(512.0) and y == pytest.approx(256.0)
    path = export_sky(tmp_path / "sky.exr", 7.9, -36.0, width=128, height=64, sun_disc=True)
    img = read_exr(path)["RGB"]
    assert img.shape == (64, 128, 3) and np.isfinite(img).all() and (img >= 0).all()
    assert (tmp_path / "sky.png").is_file()
    j, i = np.unravel_index(np.argmax(img @ np.array([0.2126, 0.7152, 0.0722])), img.shape[:2])
    x, y = equirect_pixel(unit(7.9, -36.0).numpy(), 128, 64)
    assert abs(i - int(x)) <= 1 and abs(j - int(y)) <= 1
    # without the disc, the sky is still brightest near the sun and positive everywhere
    path2 = export_sky(tmp_path / "night.exr", -8.0, 90.0, width=64, height=32)
    img2 = read_exr(path2)["RGB"]
    assert (img2[:16] @ np.array([0.2126, 0.7152, 0.0722]) > 0).all()
