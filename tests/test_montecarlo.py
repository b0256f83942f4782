"""Tests of the Monte Carlo reference (forward/montecarlo.py).

Every number compared here is produced at test time: by the analytic single-scattering formula, by
PythonicDISORT (the pure-Python DISORT, used in place of ``pydisort`` whose wheels pin a CUDA
torch), by iadpython (adding-doubling) or by the Monte Carlo itself. Monte Carlo results are compared
within ``Z`` standard errors plus, for the deterministic solvers, a discretisation tolerance measured
at test time from the solver's own convergence (the change between two resolutions).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from forward.camera import PinholeCamera
from forward.grid import DensityGrid, GridSpec
from forward.lights import ConstantSky, Medium, Sun, direction_from_angles
from forward.montecarlo import (
    MonteCarloSettings,
    grid_optical_depth,
    render_reference,
    sample_phase_cosine,
    slab_radiance,
)
from forward.phase import phase_function

Z = 4.0  # standard errors allowed (about 60 MC-vs-solver comparisons: P(any |z| > 4) ~ 0.4 %)
G = 0.85
ALBEDO = 0.99
HG = "henyey_greenstein"


# ------------------------------------------------------------------------------------------------
# reference solvers
# ------------------------------------------------------------------------------------------------


def disort_radiance(tau, albedo, g, mu0, mus, phis, nquad=128, nfourier=64, beam=True):
    """PythonicDISORT radiance (per unit beam irradiance, or per unit isotropic top radiance when
    ``beam`` is False) in propagation directions (mu > 0 up at the top, mu < 0 down at the bottom,
    diffuse only), HG Legendre moments g^l, delta-M with f = g^NQuad (< 1e-9 at NQuad = 128, i.e.
    practically no truncation) and Nakajima-Tanaka (TMS + IMS) corrections evaluated at the output
    angles. Also returns the hemispherical reflectance and diffuse / direct transmittance."""
    import PythonicDISORT
    from PythonicDISORT.subroutines import interpolate

    leg = g ** np.arange(4 * nquad)
    kw = dict(NLeg=nquad, NFourier=min(nfourier, nquad))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if beam:
            out = PythonicDISORT.pydisort(np.array([tau]), np.array([albedo]), nquad, leg[None, :], mu0, 1.0, 0.0,
                                          f_arr=np.array([leg[nquad]]), **kw)
            u = interpolate(out[4], NT_cor="eval")
        else:
            out = PythonicDISORT.pydisort(np.array([tau]), np.array([albedo]), nquad, leg[None, :], 1.0, 0.0, 0.0,
                                          b_neg=1.0, **kw)
            u = interpolate(out[4])
        rad = np.array([float(np.squeeze(u(m, 0.0 if m > 0 else tau, p % (2 * math.pi))))
                        for m, p in zip(mus, phis, strict=True)])
        fp, fm = out[1], out[2]
        refl = float(fp(0.0)) / mu0 if beam else float("nan")
        t_diff, t_dir = (float(x) / mu0 for x in fm(tau)) if beam else (float("nan"), float("nan"))
    return rad, refl, t_diff, t_dir


def iad_rt(tau, albedo, g, quad_pts):
    """iadpython total reflectance and total (diffuse + unscattered) transmittance for collimated
    normal incidence on a slab with matched boundaries (n = 1 everywhere)."""
    import iadpython

    s = iadpython.Sample(a=albedo, b=tau, g=g, n=1.0, n_above=1.0, n_below=1.0, quad_pts=quad_pts)
    ur1, ut1, _, _ = s.rt()
    return float(ur1), float(ut1)


def single_scattering(tau, albedo, g, model, rf, mu0, mu, phi):
    """Analytic order-1 radiance per unit beam irradiance leaving a homogeneous slab (mu > 0 top)."""
    s0, sv = math.sqrt(1 - mu0 * mu0), math.sqrt(1 - mu * mu)
    cos = s0 * sv * math.cos(phi) - mu0 * mu  # beam (s0, 0, -mu0) . view (sv cos phi, sv sin phi, mu)
    p = float(phase_function(torch.tensor(cos, dtype=torch.float64), g, model, rf))
    if mu > 0:
        return albedo * p * mu0 / (mu0 + mu) * -math.expm1(-tau * (1 / mu0 + 1 / mu))
    m = -mu
    if abs(m - mu0) < 1e-12:
        return albedo * p * tau / mu0 * math.exp(-tau / mu0)
    return albedo * p * mu0 / (mu0 - m) * (math.exp(-tau / mu0) - math.exp(-tau / m))


def view_set(mu0):
    """(mus, phis): reflected (mu > 0) and transmitted (mu < 0) propagation directions, including the
    exact back-scatter towards the sun and a near-forward transmitted direction (5 degrees from
    the beam)."""
    th0 = math.acos(mu0)
    mus = [0.9, 0.6, 0.2, min(mu0, 0.999), -0.9, -0.5, -0.3, -math.cos(th0 + math.radians(5.0))]
    phis = [0.0, 2.0, 1.0, math.pi, 0.0, math.pi, 0.5, 0.0]
    return mus, phis


SLAB_CASES = [(tau, mu0) for tau in (1.0, 5.0, 10.0) for mu0 in (1.0, 0.5)]


@pytest.fixture(scope="module")
def slab_runs():
    """One Monte Carlo run per (tau, mu0), shared by the DISORT and iadpython comparisons."""
    runs = {}
    for i, (tau, mu0) in enumerate(SLAB_CASES):
        mus, phis = view_set(mu0)
        runs[(tau, mu0)] = slab_radiance(tau, ALBEDO, G, HG, mu0, mus, phis, n_photons=100_000, seed=100 + i,
                                         max_order=4)
    return runs


# ------------------------------------------------------------------------------------------------
# (0) phase sampling is exact
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("model,rf", [(HG, 0.0), ("cornette_shanks", 0.0), ("cornette_shanks", 0.05), ("rayleigh", 0.0)])
def test_phase_sampling_matches_phase_function(model, rf):
    n = 400_000
    gen = torch.Generator().manual_seed(5)
    mu = sample_phase_cosine(n, G, model, rf, gen)
    edges = torch.cos(torch.linspace(math.pi, 0.0, 41, dtype=torch.float64))  # equal-angle bins
    counts = torch.histogram(mu, bins=edges).hist
    # expected bin probabilities: 2 pi * integral of p(mu) dmu, fine midpoint rule per bin
    sub = torch.linspace(0, 1, 2001, dtype=torch.float64)[:-1] + 0.5 / 2000
    lo, hi = edges[:-1, None], edges[1:, None]
    x = lo + (hi - lo) * sub[None, :]
    prob = 2 * math.pi * phase_function(x, G, model, rf).mean(-1) * (hi - lo)[:, 0]
    assert abs(float(prob.sum()) - 1.0) < 1e-4
    expected = n * prob
    z = (counts - expected) / torch.sqrt(expected)
    assert float(z.abs().max()) < 4.5, z


# ------------------------------------------------------------------------------------------------
# (1) order 1 vs the analytic single-scattering formula
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "tau,mu0,model,rf",
    [(0.5, 1.0, HG, 0.0), (2.0, 0.5, HG, 0.0), (5.0, 0.7, "cornette_shanks", 0.05)],
)
def test_slab_single_scattering_matches_formula(tau, mu0, model, rf):
    mus = [0.95, 0.6, 0.3, mu0, -0.95, -0.6, -mu0, -0.25]
    phis = [0.0, 2.0, math.pi, math.pi, 0.0, 1.0, 0.0, math.pi]
    r = slab_radiance(tau, ALBEDO, G, model, mu0, mus, phis, n_photons=100_000, seed=1, max_order=1,
                      rayleigh_fraction=rf, all_orders=False)
    for i, (m, p) in enumerate(zip(mus, phis, strict=True)):
        ref = single_scattering(tau, ALBEDO, G, model, rf, mu0, m, p)
        mc, se = float(r["radiance_per_order"][1, i]), float(r["radiance_per_order_stderr"][1, i])
        assert abs(mc - ref) <= Z * se + 1e-12, (m, p, mc, se, ref)
        assert se < 0.15 * ref  # the estimator is precise, so the comparison is meaningful


# ------------------------------------------------------------------------------------------------
# (2) radiances vs PythonicDISORT
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("tau,mu0", SLAB_CASES)
def test_slab_radiance_matches_disort(slab_runs, tau, mu0):
    mus, phis = view_set(mu0)
    r = slab_runs[(tau, mu0)]
    d128, refl128, td128, tdir128 = disort_radiance(tau, ALBEDO, G, mu0, mus, phis, nquad=128)
    d64, refl64, td64, _ = disort_radiance(tau, ALBEDO, G, mu0, mus, phis, nquad=64)
    disc = np.abs(d128 - d64)  # measured discretisation change, an upper estimate of d128's error
    assert np.all(disc <= 0.01 * d128 + 1e-6), disc / d128  # DISORT itself has converged
    mc, se = r["radiance"].numpy(), r["radiance_stderr"].numpy()
    assert np.all(se < 0.03 * mc)
    z = (mc - d128) / np.sqrt(se**2)
    assert np.all(np.abs(mc - d128) <= Z * se + disc + 1e-4 * d128), dict(mc=mc, se=se, disort=d128, z=z)
    # hemispherical fluxes (DISORT fluxes), also for oblique incidence where iadpython cannot be used
    for key, ref, ref64 in (("reflectance", refl128, refl64), ("transmittance", td128, td64)):
        m, s = float(r[key]), float(r[key + "_stderr"])
        assert abs(m - ref) <= Z * s + abs(ref - ref64) + 1e-5, (key, m, s, ref)
    assert abs(float(r["direct_transmittance"]) - tdir128) < 1e-9


# ------------------------------------------------------------------------------------------------
# (3) hemispherical reflectance / total transmittance vs iadpython (normal incidence only)
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("tau", [1.0, 5.0, 10.0])
def test_slab_fluxes_match_iadpython(slab_runs, tau):
    # iadpython 0.5.3 implements only normal incidence (Sample.rt_matrices returns zero layers for
    # nu_0 != 1); its g is the HG asymmetry, b the optical thickness, a the albedo; with n = 1 on
    # all sides UR1 is the total reflectance and UT1 the total transmittance including the
    # unscattered beam. Its quadrature is unstable above ~28 points, so 16 and 24 are used and their
    # difference is the discretisation tolerance.
    r = slab_runs[(tau, 1.0)]
    ur16, ut16 = iad_rt(tau, ALBEDO, G, 16)
    ur24, ut24 = iad_rt(tau, ALBEDO, G, 24)
    mR, sR = float(r["reflectance"]), float(r["reflectance_stderr"])
    mT, sT = float(r["total_transmittance"]), float(r["transmittance_stderr"])
    assert abs(mR - ur24) <= Z * sR + abs(ur24 - ur16) + 1e-5, (mR, sR, ur24, ur16)
    assert abs(mT - ut24) <= Z * sT + abs(ut24 - ut16) + 1e-5, (mT, sT, ut24, ut16)
    # the per-order flux tables add up to the totals
    assert abs(float(r["reflectance_per_order"].sum()) - mR) < 1e-10
    assert abs(float(r["transmittance_per_order"].sum()) - mT) < 1e-10


# ------------------------------------------------------------------------------------------------
# (4) the grid path tracer on a periodic slab grid vs the slab Monte Carlo and DISORT
# ------------------------------------------------------------------------------------------------


def _slab_grid(tau):
    """A laterally periodic 2 x 2 x 4 grid of uniform density over z in [0, 0.5] km, scaled so that
    the vertical optical depth of the path tracer's field (trilinear inside the box, ramping to
    half the voxel value on the z faces) is ``tau``; a plane-parallel medium with uniform albedo and
    phase function depends only on its total optical depth, so it is the homogeneous slab."""
    spec = GridSpec((0.0, 0.0, 0.0), (1.0, 1.0, 0.5), (2, 2, 4))
    grid = DensityGrid(torch.ones(2, 2, 4, dtype=torch.float64), spec)
    unit = Medium(extinction_scale=1.0, albedo=ALBEDO, g=G, phase_model=HG, rayleigh_fraction=0.0)
    o, d = torch.tensor([[0.3, 0.7, 2.0]], dtype=torch.float64), torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64)
    tau1 = float(grid_optical_depth(grid, unit, o, d, periodic_xy=True)[0])
    medium = Medium(extinction_scale=tau / tau1, albedo=ALBEDO, g=G, phase_model=HG, rayleigh_fraction=0.0)
    tau_check = float(grid_optical_depth(grid, medium, o, d, periodic_xy=True)[0])
    assert abs(tau_check - tau) < 1e-6
    return grid, medium


def _slab_views(camera, sun):
    """Propagation directions (mu, relative azimuth) of the light reaching each pixel."""
    _, d = camera.generate_rays()
    v = -d.reshape(-1, 3)
    b = -sun.direction
    phi = torch.atan2(v[:, 1], v[:, 0]) - torch.atan2(b[1], b[0])
    return v[:, 2].tolist(), phi.tolist(), float(-b[2])


@pytest.mark.parametrize(
    "tau,sun_elev,cam_z,look",
    [(2.0, 30.0, 3.0, (1.0, 0.2, -2.75)),  # reflection, sun at 60 deg zenith, forward-ish views
     (1.0, 90.0, -2.0, (0.3, -0.2, 2.0))],  # transmission, sun overhead, camera below looking up
)
def test_grid_path_tracer_matches_slab(tau, sun_elev, cam_z, look):
    grid, medium = _slab_grid(tau)
    sun = Sun(direction_from_angles(sun_elev, 20.0).to(torch.float64), torch.tensor([1.0, 0.5, 2.0], dtype=torch.float64))
    sky = ConstantSky(torch.zeros(3, dtype=torch.float64))
    pos = torch.tensor([0.5, 0.5, cam_z], dtype=torch.float64)
    cam = PinholeCamera(pos, pos + torch.tensor(look, dtype=torch.float64), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64),
                        20.0, 2, 2)
    res = render_reference(grid, medium, sun, sky, cam,
                           MonteCarloSettings(samples_per_pixel=40_000, max_order=4, seed=11, periodic_xy=True))
    mus, phis, mu0 = _slab_views(cam, sun)
    ref = slab_radiance(tau, ALBEDO, G, HG, mu0, mus, phis, n_photons=200_000, seed=12, max_order=4)
    dis, *_ = disort_radiance(tau, ALBEDO, G, mu0, mus, phis, nquad=128)
    got = res.radiance.reshape(-1, 3) / sun.irradiance  # per unit irradiance, every channel
    se = res.stderr.reshape(-1, 3) / sun.irradiance
    want = ref["radiance"][:, None]
    se_tot = torch.sqrt(se**2 + ref["radiance_stderr"][:, None] ** 2)
    assert torch.all((got - want).abs() <= Z * se_tot), ((got - want) / se_tot)
    assert torch.all((got - torch.tensor(dis)[:, None]).abs() <= Z * se + 1e-3 * torch.tensor(dis)[:, None])
    # low orders too (order 1 is a sharp test of NEE + the phase function + the sun geometry)
    for n in (1, 2):
        g_n = res.per_order[n].reshape(-1, 3) / sun.irradiance
        s_n = torch.sqrt((res.per_order_stderr[n].reshape(-1, 3) / sun.irradiance) ** 2
                         + ref["radiance_per_order_stderr"][n][:, None] ** 2)
        assert torch.all((g_n - ref["radiance_per_order"][n][:, None]).abs() <= Z * s_n)
    # the camera-ray transmittance is exp(-tau / |mu|)
    t_exact = torch.exp(-tau / torch.tensor(mus, dtype=torch.float64).abs())
    assert torch.all((res.transmittance.reshape(-1) - t_exact).abs() <= Z * res.transmittance_stderr.reshape(-1))


def test_grid_sky_light_matches_disort_diffuse_illumination():
    """Constant sky above, black ground below (ground_radiance = 0): the slab is lit by isotropic
    radiance from the upper hemisphere, DISORT's b_neg = 1 with a black lower boundary."""
    tau = 2.0
    grid, medium = _slab_grid(tau)
    sun = Sun(direction_from_angles(45.0, 0.0).to(torch.float64), torch.zeros(3, dtype=torch.float64))
    sky = ConstantSky(torch.ones(3, dtype=torch.float64), ground_radiance=torch.zeros(3, dtype=torch.float64))
    for z, look in ((3.0, -1.0), (-3.0, 1.0)):
        pos = torch.tensor([0.5, 0.5, z], dtype=torch.float64)
        cam = PinholeCamera(pos, pos + torch.tensor([0.4, 0.0, look], dtype=torch.float64),
                            torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 30.0, 2, 1)
        res = render_reference(grid, medium, sun, sky, cam,
                               MonteCarloSettings(samples_per_pixel=20_000, seed=3, periodic_xy=True))
        mus, phis, _ = _slab_views(cam, sun)
        d128, *_ = disort_radiance(tau, ALBEDO, G, 1.0, mus, phis, nquad=128, beam=False)
        d64, *_ = disort_radiance(tau, ALBEDO, G, 1.0, mus, phis, nquad=64, beam=False)
        got, se = res.radiance[..., 0].reshape(-1).numpy(), res.stderr[..., 0].reshape(-1).numpy()
        assert np.all(np.abs(got - d128) <= Z * se + np.abs(d128 - d64) + 1e-4), (got, se, d128)
        if z < 0:  # looking up: order 0 is the sky through the slab
            o0 = res.per_order[0, ..., 0].reshape(-1).numpy()
            s0 = res.per_order_stderr[0, ..., 0].reshape(-1).numpy()
            assert np.all(np.abs(o0 - np.exp(-tau / np.abs(mus))) <= Z * s0), (o0, s0)


def test_conservative_cloud_in_uniform_sky_is_invisible():
    """Albedo 1 in a sky of uniform radiance L from all directions: the radiance is L everywhere
    (the equilibrium solution), for any cloud shape; a finite (non-periodic) grid."""
    n = 6
    spec = GridSpec((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), (n, n, n))
    c = spec.voxel_centres(dtype=torch.float64)
    vals = torch.exp(-(c**2).sum(-1) / 0.4) * 3.0
    grid = DensityGrid(vals, spec)
    medium = Medium(extinction_scale=4.0, albedo=1.0, g=G, phase_model="cornette_shanks", rayleigh_fraction=0.05)
    sun = Sun(direction_from_angles(40.0, 10.0).to(torch.float64), torch.zeros(3, dtype=torch.float64))
    L = torch.tensor([0.2, 0.5, 1.0], dtype=torch.float64)
    sky = ConstantSky(L)
    cam = PinholeCamera(torch.tensor([0.2, -5.0, 0.3], dtype=torch.float64), torch.zeros(3, dtype=torch.float64),
                        torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 25.0, 3, 3)
    res = render_reference(grid, medium, sun, sky, cam, MonteCarloSettings(samples_per_pixel=3000, seed=2, max_order=3))
    assert float(res.transmittance.min()) < 0.2  # the centre pixel sees a thick cloud
    err = (res.radiance - L).abs()
    assert torch.all(err <= Z * res.stderr + 1e-12), err / res.stderr


# ------------------------------------------------------------------------------------------------
# (5) per-order sums and (6) determinism
# ------------------------------------------------------------------------------------------------


def _small_scene(seed, spp=64):
    spec = GridSpec((-1.0, -1.0, -0.5), (1.0, 1.0, 0.5), (5, 5, 3))
    c = spec.voxel_centres(dtype=torch.float64)
    grid = DensityGrid(torch.exp(-(c**2).sum(-1) / 0.3) * 2.0, spec)
    medium = Medium(extinction_scale=3.0, albedo=0.99, g=G, phase_model="cornette_shanks", rayleigh_fraction=0.05)
    sun = Sun(direction_from_angles(50.0, 30.0).to(torch.float64), torch.tensor([1.0, 0.9, 0.8], dtype=torch.float64))
    sky = ConstantSky(torch.tensor([0.1, 0.2, 0.4], dtype=torch.float64),
                      ground_radiance=torch.tensor([0.05, 0.05, 0.05], dtype=torch.float64))
    cam = PinholeCamera(torch.tensor([0.0, -4.0, 1.0], dtype=torch.float64), torch.zeros(3, dtype=torch.float64),
                        torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 35.0, 4, 3)
    st = MonteCarloSettings(samples_per_pixel=spp, max_order=3, seed=seed, batch_size=500)  # 2 batches
    return render_reference(grid, medium, sun, sky, cam, st)


def test_per_order_sums_equal_total():
    res = _small_scene(4)
    assert res.per_order.shape == (4, 3, 4, 3)
    assert torch.allclose(res.per_order.sum(0), res.radiance, rtol=1e-12, atol=1e-14)
    assert torch.all(res.per_order >= 0) and torch.all(res.stderr >= 0)
    assert float(res.per_order[1:].sum()) > 0  # the sun is seen through scattering
    r = slab_radiance(3.0, 0.99, G, "cornette_shanks", 0.6, [0.7, -0.7], [0.0, 1.0], n_photons=20_000, seed=3,
                      max_order=3, rayleigh_fraction=0.05)
    assert torch.allclose(r["radiance_per_order"].sum(0), r["radiance"], rtol=1e-12)
    assert abs(float(r["reflectance_per_order"].sum() - r["reflectance"])) < 1e-12
    assert abs(float(r["transmittance_per_order"].sum() - r["total_transmittance"])) < 1e-12


def test_determinism_for_fixed_seed():
    a, b, c = _small_scene(7), _small_scene(7), _small_scene(8)
    assert torch.equal(a.radiance, b.radiance) and torch.equal(a.per_order, b.per_order)
    assert torch.equal(a.transmittance, b.transmittance) and torch.equal(a.stderr, b.stderr)
    assert not torch.equal(a.radiance, c.radiance)
    s1 = slab_radiance(2.0, 0.99, G, HG, 0.8, [0.5], [0.0], n_photons=5000, seed=9)
    s2 = slab_radiance(2.0, 0.99, G, HG, 0.8, [0.5], [0.0], n_photons=5000, seed=9)
    assert torch.equal(s1["radiance"], s2["radiance"]) and torch.equal(s1["reflectance"], s2["reflectance"])
