"""A uniform slab rendered with the ray marcher equals the analytic plane-parallel single-scattering
solution (per unit irradiance) and exp(-tau/mu) transmittance, at interior pixels."""

import math

import pytest
import torch

from forward.camera import PinholeCamera
from forward.grid import DensityGrid, GridSpec
from forward.lights import ConstantSky, Medium, Sun
from forward.phase import phase_function
from forward.render import RenderSettings, render

THICK = 1.0  # km
HALF = 12.0  # km lateral half width


def slab_scene(tau, dtype=torch.float64):
    nz_slab, pad = 32, 1
    nz = nz_slab + 2 * pad
    h = THICK / nz_slab
    spec = GridSpec((-HALF, -HALF, -pad * h), (HALF, HALF, THICK + pad * h), (48, 48, nz))
    values = torch.zeros(spec.shape, dtype=dtype)
    values[:, :, pad : pad + nz_slab] = 1.0  # edges at voxel faces: the trilinear ramp keeps tau exact
    return DensityGrid(values, spec), Medium(tau / THICK, 0.9, 0.7, "henyey_greenstein", 0.0)


def analytic(tau, omega, p, mu0, mu, reflect):
    if reflect:
        return omega * p * mu0 / (mu0 + mu) * (1 - torch.exp(-tau * (1 / mu0 + 1 / mu)))
    same = (mu - mu0).abs() < 1e-9
    diff = omega * p * mu0 / torch.where(same, torch.ones_like(mu), mu0 - mu) * (torch.exp(-tau / mu0) - torch.exp(-tau / mu))
    return torch.where(same, omega * p * tau / mu0 * torch.exp(-tau / mu0), diff)


@pytest.mark.parametrize("sun_zenith", [0.0, 60.0])
@pytest.mark.parametrize("view_zenith", [20.0, 50.0])
@pytest.mark.parametrize("reflect", [True, False])
def test_slab_single_scattering(sun_zenith, view_zenith, reflect):
    tau = 1.0
    grid, medium = slab_scene(tau)
    sz = math.radians(sun_zenith)
    sun_dir = torch.tensor([math.sin(sz), 0.0, math.cos(sz)], dtype=torch.float64)
    vz = math.radians(view_zenith)
    dist = 3.0
    target = torch.tensor([0.0, 0.0, 0.5 * THICK], dtype=torch.float64)
    # camera above the slab (reflection) or below it (transmission), looking along -y-ish azimuth
    side = 1.0 if reflect else -1.0
    pos = target + dist * torch.tensor([0.0, -math.sin(vz), side * math.cos(vz)], dtype=torch.float64)
    cam = PinholeCamera(pos, target, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 12.0, 9, 9)
    sun = Sun(sun_dir, torch.ones(3, dtype=torch.float64))
    sky = ConstantSky(torch.zeros(3, dtype=torch.float64))
    res = render(grid, medium, sun, sky, cam, RenderSettings(step_voxels=0.25))
    _, d = cam.generate_rays()
    mu = -side * d[..., 2]
    mu0 = math.cos(sz)
    cos_theta = (d * sun_dir).sum(-1)  # light arrives along -sun_dir, leaves along -d
    p = phase_function(cos_theta, 0.7, "henyey_greenstein", 0.0)
    expected = analytic(tau, 0.9, p, torch.tensor(mu0, dtype=torch.float64), mu, reflect)
    got = res.radiance[..., 0]
    inner = (slice(2, 7), slice(2, 7))
    rel = ((got - expected).abs() / expected)[inner]
    print(f"slab max rel err {float(rel.max()):.5f}")
    assert float(rel.max()) < 0.01, f"max relative error {float(rel.max()):.4f}"
    t_expected = torch.exp(-tau / mu)
    assert float(((res.transmittance - t_expected).abs() / t_expected)[inner].max()) < 0.01


def test_background_is_sky_through_transmittance():
    grid, medium = slab_scene(2.0)
    cam = PinholeCamera(torch.tensor([0.0, 0.0, 4.0], dtype=torch.float64), torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64),
                        torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), 10.0, 5, 5)
    sky = ConstantSky(torch.tensor([0.2, 0.3, 0.4], dtype=torch.float64))
    sun = Sun(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
    res = render(grid, medium, sun, sky, cam)
    assert torch.allclose(res.components["background"], sky.radiance * res.transmittance[..., None])
    assert torch.allclose(res.transmittance[2, 2], torch.exp(torch.tensor(-2.0, dtype=torch.float64)), rtol=1e-3)


def thick_slab(nz, sigma_h, cubic, dtype=torch.float64):
    """Slab 1 km thick on ``nz`` cells holding ``sigma_h`` optical depth each, 12 km wide; cubic voxels
    or flat ones (0.5 km across)."""
    h = THICK / nz
    half = 6.0
    nxy = int(round(2 * half / h)) if cubic else 24
    spec = GridSpec((-half, -half, -h), (half, half, THICK + h), (nxy, nxy, nz + 2))
    values = torch.zeros(spec.shape, dtype=dtype)
    values[:, :, 1 : 1 + nz] = 1.0
    tau = sigma_h * nz
    return DensityGrid(values, spec), Medium(tau / THICK, 0.9, 0.7, "henyey_greenstein", 0.0), tau


def _slab_error(grid, medium, tau, sun_zenith, view_zenith, reflect, first_order):
    sz = math.radians(sun_zenith)
    sun_dir = torch.tensor([math.sin(sz), 0.0, math.cos(sz)], dtype=torch.float64)
    vz = math.radians(view_zenith)
    target = torch.tensor([0.0, 0.0, 0.5 * THICK], dtype=torch.float64)
    side = 1.0 if reflect else -1.0
    pos = target + 3.0 * torch.tensor([0.0, -math.sin(vz), side * math.cos(vz)], dtype=torch.float64)
    cam = PinholeCamera(pos, target, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 4.0, 7, 7)
    res = render(grid, medium, Sun(sun_dir, torch.ones(3, dtype=torch.float64)),
                 ConstantSky(torch.zeros(3, dtype=torch.float64)), cam, RenderSettings(first_order=first_order))
    _, d = cam.generate_rays()
    mu = -side * d[..., 2]
    p = phase_function((d * sun_dir).sum(-1), 0.7, "henyey_greenstein", 0.0)
    expected = analytic(torch.tensor(tau, dtype=torch.float64), 0.9, p, torch.tensor(math.cos(sz), dtype=torch.float64),
                        mu, reflect)
    return float(((res.radiance[..., 0] - expected).abs() / expected)[2:5, 2:5].max())


@pytest.mark.parametrize("sigma_h", [1.25, 4.0])
@pytest.mark.parametrize("sun_zenith, view_zenith", [(0.0, 50.0), (60.0, 20.0), (75.0, 50.0)])
@pytest.mark.parametrize("reflect", [True, False])
def test_single_scattering_exact_in_optically_thick_voxels(sigma_h, sun_zenith, view_zenith, reflect):
    """First order within 1 % of the analytic slab at sigma h up to 4 per voxel (flat voxels: the sun
    sweep runs along z; forward/first_order.py). The plain midpoint march is 5-85 % off in these cases
    (docs/data/first_order_thick_voxels.csv)."""
    grid, medium, tau = thick_slab(16, sigma_h, cubic=False)
    err = _slab_error(grid, medium, tau, sun_zenith, view_zenith, reflect, "exact")
    assert err < 0.01, f"exact first order off by {err:.4f}"


@pytest.mark.parametrize("sun_zenith, view_zenith", [(0.0, 20.0), (60.0, 50.0), (75.0, 20.0)])
def test_single_scattering_exact_in_thick_cubic_voxels(sun_zenith, view_zenith):
    """Cubic voxels (the sweep runs along x for an oblique sun), reflection, sigma h = 2: within 1 %;
    the midpoint march is over 10 % low in every one of these cases."""
    grid, medium, tau = thick_slab(16, 2.0, cubic=True)
    assert _slab_error(grid, medium, tau, sun_zenith, view_zenith, True, "exact") < 0.01
    assert _slab_error(grid, medium, tau, sun_zenith, view_zenith, True, "midpoint") > 0.10


@pytest.mark.parametrize("sun_zenith, view_zenith, reflect", [(0.0, 20.0, True), (60.0, 50.0, True),
                                                              (0.0, 20.0, False), (60.0, 50.0, False)])
def test_ordinates_first_order_is_the_tms_single_scattering(sun_zenith, view_zenith, reflect):
    """With the discrete ordinates the first order is the TMS one (forward/render.py): the part of p
    that the delta-M scaled problem keeps is attenuated with the scaled optical depths c tau, the
    forward peak with the true ones. On a slab both are the analytic single scattering, the first at
    c tau divided by c. (With the true depths throughout, the first order of the scaled solve's
    paths through the peak is lost: 18 % here in reflection.)"""
    from forward.ordinates import delta_m_scaling, kept_phase

    tau, n = 1.0, 4
    grid, medium = slab_scene(tau)
    sz = math.radians(sun_zenith)
    sun_dir = torch.tensor([math.sin(sz), 0.0, math.cos(sz)], dtype=torch.float64)
    vz = math.radians(view_zenith)
    target = torch.tensor([0.0, 0.0, 0.5 * THICK], dtype=torch.float64)
    side = 1.0 if reflect else -1.0
    # reflection seen from the sun's side (back-scattering), transmission from the far side (the peak)
    pos = target + 3.0 * torch.tensor([side * math.sin(vz), 0.0, side * math.cos(vz)], dtype=torch.float64)
    cam = PinholeCamera(pos, target, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), 12.0, 9, 9)
    res = render(grid, medium, Sun(sun_dir, torch.ones(3, dtype=torch.float64)),
                 ConstantSky(torch.zeros(3, dtype=torch.float64)), cam,
                 RenderSettings(step_voxels=0.25, multiple_scattering="discrete_ordinates", ordinates_n=n))
    _, d = cam.generate_rays()
    mu = -side * d[..., 2]
    mu0 = torch.tensor(math.cos(sz), dtype=torch.float64)
    cos_theta = (d * sun_dir).sum(-1)
    p = phase_function(cos_theta, 0.7, "henyey_greenstein", 0.0)
    dm = delta_m_scaling(medium, 0.9, n)
    c = float(dm.factor)
    peak = torch.minimum((p - kept_phase(dm, cos_theta)).clamp_min(0.0), p) * (2 * cos_theta).clamp(0.0, 1.0)
    kept = p - peak
    assert (float(peak.max()) > 0.1 * float(p.max())) == (not reflect)  # the peak matters in transmission only
    expected = analytic(tau, 0.9, peak, mu0, mu, reflect) + analytic(c * tau, 0.9, kept, mu0, mu, reflect) / c
    unscaled = analytic(tau, 0.9, p, mu0, mu, reflect)
    got = res.components["sun_single"][..., 0]
    inner = (slice(2, 7), slice(2, 7))
    assert float(((got - expected).abs() / expected)[inner].max()) < 0.01
    assert float(((got - unscaled).abs() / unscaled)[inner].min()) > 0.03  # the scaling changes it
