"""``multiple_scattering = "auto"`` (forward/auto.py): the cheapest method whose estimated error meets
``render.tolerance``. Its estimate of single scattering's error is checked against the Monte Carlo's
share of orders >= 2 (docs/data/ms_failure_maps.csv), its choice against the methods' known failures,
and its image against an explicit render of what it chose."""

from __future__ import annotations

import dataclasses
import functools
import math

import pytest
import torch

from forward.auto import candidates, cloud_pixels, relative_norm
from forward.camera import PinholeCamera
from forward.grid import slab_grid
from forward.lights import ConstantSky, Medium, Sun
from forward.render import RenderSettings, render

_SUN = Sun(torch.tensor([math.sin(math.radians(60)), 0.0, math.cos(math.radians(60))]), torch.ones(3))


def _camera(mu, phi, pixels=3):
    """Camera seeing light that leaves the slab along (mu, phi) (experiments/ms_failure_maps.py)."""
    sn = math.sqrt(1 - mu * mu)
    dv = torch.tensor([sn * math.cos(phi + math.pi), sn * math.sin(phi + math.pi), mu])
    c = torch.tensor([0.0, 0.0, 0.5])
    return PinholeCamera(c + 4 * dv, c, torch.tensor([0.0, 1.0, 0.0]), 2.0, pixels, pixels)


@functools.lru_cache(maxsize=None)
def _auto(tau, tolerance, pixels=3, dtype=torch.float32):
    med = Medium(tau, 0.99, 0.85, "henyey_greenstein", 0.0)
    return render(slab_grid(nz=8, half=1.0, dtype=dtype), med, _SUN, ConstantSky(torch.zeros(3, dtype=dtype)),
                  _camera(0.866, math.pi, pixels), RenderSettings(multiple_scattering="auto", tolerance=tolerance))


# view R150 (scattering angle 150 deg, sun at 60 deg) of the failure maps' slabs (3 km wide, 16 cells,
# MC 200k photons): 1 - mc_o1 / mc_total, the share of orders >= 2 in the reflected radiance
MC_SHARE_BEYOND_FIRST = {1.0: 1 - 0.0013421 / 0.0070822, 20.0: 1 - 0.0014024 / 0.066555}


@pytest.mark.parametrize("tau", [1.0, 20.0])
def test_single_scattering_error_estimate_matches_the_monte_carlo(tau):
    # the estimated error of "none" is the estimated share of orders >= 2; the MC measured it (on a
    # larger, finer slab: agreement within 0.15 is what the 2 km, 8-cell slab allows)
    out = _auto(tau, 0.02)
    est = out.info["auto"]["estimated_error"]["none"]
    assert abs(est - MC_SHARE_BEYOND_FIRST[tau]) < 0.15, (est, MC_SHARE_BEYOND_FIRST[tau])


def test_auto_rejects_the_diffusion_where_it_fails():
    # tau 1, R150: the diffusion is +55 % off by the MC (docs/data/ms_failure_maps.csv): auto must see
    # it and choose an ordinates solve
    rep = _auto(1.0, 0.25).info["auto"]
    assert rep["estimated_error"]["diffusion"] > 0.25
    assert rep["chosen"].startswith("discrete_ordinates"), rep
    assert rep["met"] and rep["estimated_error"][rep["chosen"]] <= 0.25


def test_auto_takes_single_scattering_for_a_thin_cloud_and_not_for_a_thick_one():
    thin = _auto(0.05, 0.1).info["auto"]
    assert thin["chosen"] == "none" and thin["met"], thin
    thick = _auto(20.0, 0.02).info["auto"]
    assert thick["chosen"] != "none" and thick["estimated_error"]["none"] > 0.9


def test_choice_never_gets_cheaper_as_the_tolerance_tightens():
    order = [c[0] for c in candidates()]
    ranks = [order.index(_auto(1.0, t).info["auto"]["chosen"]) for t in (0.9, 0.25, 0.02)]
    assert ranks == sorted(ranks), ranks
    assert ranks[0] < ranks[-1]


def test_unmet_tolerance_is_reported_with_the_reason():
    rep = _auto(20.0, 0.02).info["auto"]
    est = rep["estimated_error"]
    assert not rep["met"] and len(est) == len(candidates())  # every candidate was looked at
    # the cheapest within a quarter of the tolerance of the best estimate
    order = [c[0] for c in candidates()]
    ok = [lab for lab in order if est[lab] <= min(est.values()) + 0.25 * 0.02]
    assert rep["chosen"] == ok[0], rep
    assert "tolerance 0.02" in rep["why"]
    if rep["spatial_error"] is None or rep["spatial_error"] > 0.02:
        assert "render.ms_downsample" in rep["why"]


def test_auto_does_not_trust_an_extrapolation_out_of_its_range():
    """A tau-50 slab seen from below (T60 of the failure maps): on a grid twice as coarse the cells
    are 12.5 optical depths thick and the n = 2 image is far too bright, so 2C - A extrapolated to 3 %
    of C and auto once chose single scattering (-100 %: all the transmitted light is multiply
    scattered). Now it reports the spatial error as not estimated, never claims the tolerance, and
    keeps an ordinates solve."""
    med = Medium(50.0, 0.99, 0.85, "henyey_greenstein", 0.0)
    out = render(slab_grid(nz=16, half=1.5), med, _SUN, ConstantSky(torch.zeros(3)), _camera(-1.0, 0.0),
                 RenderSettings(multiple_scattering="auto"))
    rep = out.info["auto"]
    assert rep["spatial_estimated"] is False and rep["spatial_error"] is None and not rep["met"], rep
    assert rep["chosen"].startswith("discrete_ordinates"), rep
    assert rep["estimated_error"]["none"] > 0.9
    assert "could not be estimated" in rep["why"] and "render.ms_downsample" in rep["why"]


def test_auto_image_is_the_chosen_methods_image():
    out = _auto(1.0, 0.25, 4)
    label = out.info["auto"]["chosen"]
    method, n = next((m, k) for lab, m, k in candidates() if lab == label)
    med = Medium(1.0, 0.99, 0.85, "henyey_greenstein", 0.0)
    ref = render(slab_grid(nz=8, half=1.0), med, _SUN, ConstantSky(torch.zeros(3)), _camera(0.866, math.pi, 4),
                 RenderSettings(multiple_scattering=method, ordinates_n=n))
    assert torch.equal(out.radiance, ref.radiance)
    assert "auto_choice" in out.timings


def test_auto_gradient_is_the_chosen_methods_gradient():
    grid = slab_grid(nz=8, half=1.0, dtype=torch.float64)
    scale = torch.tensor(1.0, dtype=torch.float64, requires_grad=True)
    cam = _camera(0.866, math.pi)

    def go(settings):
        med = Medium(scale, 0.99, 0.85, "henyey_greenstein", 0.0)
        out = render(grid, med, _SUN, ConstantSky(torch.zeros(3, dtype=torch.float64)), cam, settings)
        (g,) = torch.autograd.grad(out.radiance.sum(), scale)
        return out, g

    out, g_auto = go(RenderSettings(multiple_scattering="auto", tolerance=0.25))
    label = out.info["auto"]["chosen"]
    method, n = next((m, k) for lab, m, k in candidates() if lab == label)
    _, g_ref = go(RenderSettings(multiple_scattering=method, ordinates_n=n))
    assert float(g_auto) != 0.0 and torch.allclose(g_auto, g_ref, rtol=1e-10), (g_auto, g_ref)


def test_helpers():
    alpha = torch.tensor([[0.0, 0.2], [0.6, 0.9]])
    assert cloud_pixels(alpha).tolist() == [[False, False], [True, True]]
    assert cloud_pixels(alpha * 0.2).tolist() == [[False, False], [True, True]]  # thin: above half the top
    assert not cloud_pixels(torch.zeros(2, 2)).any()
    diff = torch.zeros(2, 2, 3)
    diff[1, 1] = 2.0
    mask = torch.tensor([[False, False], [True, True]])
    assert relative_norm(diff, mask, 4.0) == pytest.approx(math.sqrt(2.0) / 4.0)
    assert relative_norm(diff, mask, 0.0) == 0.0


def test_tolerance_is_validated():
    with pytest.raises(ValueError, match="render.tolerance"):
        RenderSettings(tolerance=0.0)
    with pytest.raises(ValueError, match="render.tolerance"):
        dataclasses.replace(RenderSettings(), tolerance=1.5)


@pytest.mark.parametrize("mu, phi", [(0.866, math.pi), (0.5, 0.0), (-0.5, 0.0)])
def test_angular_error_estimate_is_conservative_on_a_slab(mu, phi):
    """auto's own angular estimate at n = 4 (the report's ``angular_error_n4``, from the law
    e_a(n) = (4 / n) |C - B| in forward/auto.py) against the ordinates' own convergence on a tau-5
    slab (16 cells; reflected 30 deg from the zenith on the sun's side and 60 deg on the far side,
    transmitted 60 deg from the nadir on the far side): not below |C - R|, R the same grid at n = 10 (measured 2026-12-21 with the
    TMS first order: 6.1 / 27.6 / 25.0 % against 3.4 / 3.6 / 16.0 %). A 1/n^2 law, which matches the
    cumulus against Mitsuba at n >= 4, was below it in 6 of 9 slab views (tau 2, 5, 10) and was not
    adopted."""
    med = Medium(5.0, 0.99, 0.85, "henyey_greenstein", 0.0)
    grid = slab_grid(nz=16, half=1.5)
    cam = _camera(mu, phi, pixels=3)
    sky = ConstantSky(torch.zeros(3))

    def img(n):
        st = RenderSettings(multiple_scattering="discrete_ordinates", ordinates_n=n)
        return render(grid, med, _SUN, sky, cam, st).radiance.detach().double()

    rep = render(grid, med, _SUN, sky, cam, RenderSettings(multiple_scattering="auto")).info["auto"]
    c, r = img(4), img(10)
    measured = relative_norm(c - r, torch.ones(c.shape[:2], dtype=torch.bool), float(r.mean()))
    assert rep["angular_error_n4"] >= measured, (rep["angular_error_n4"], measured)
