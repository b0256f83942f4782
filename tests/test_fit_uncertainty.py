"""Priors, the block noise estimate and the posterior: analytic cases and tiny fits whose answer is
known (a prior much narrower than the data pins the value and is reported as the prior's; a very
wide one leaves the image to decide)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from cloudfit.fit import FitOptions, fit, render_scene_target
from cloudfit.fit.params import ELEV_MAX, CloudState, FitParameters
from cloudfit.fit.priors import Prior, block_noise_variance, build_priors, level_block
from cloudfit.fit.targets import random_cloud_scene


@pytest.fixture(scope="module", autouse=True)
def _threads():
    torch.set_num_threads(1)


def test_block_noise_of_independent_residuals_is_their_variance():
    gen = torch.Generator().manual_seed(0)
    r = 0.3 * torch.randn(1, 64, 64, 3, generator=gen, dtype=torch.float64)
    est = block_noise_variance(r, torch.ones(64, 64, dtype=torch.float64), 8)
    assert est["iid_variance"] == pytest.approx(0.09, rel=0.05)
    assert est["variance"] == pytest.approx(0.09, rel=0.25)  # 64 blocks: the block estimate is noisier
    assert est["blocks"] == 64


def test_block_noise_counts_a_block_of_equal_residuals_once():
    """Residuals equal within each 8x8 block (all three channels): E[S^2]/n = n sigma^2, i.e. the
    192 entries of a block carry one residual's information."""
    gen = torch.Generator().manual_seed(1)
    e = 0.1 * torch.randn(8, 8, generator=gen, dtype=torch.float64)
    r = e.repeat_interleave(8, 0).repeat_interleave(8, 1)[None, ..., None].expand(1, 64, 64, 3)
    est = block_noise_variance(r, torch.ones(64, 64, dtype=torch.float64), 8)
    iid = float((r ** 2).mean())
    assert est["iid_variance"] == pytest.approx(iid, rel=1e-9)
    assert est["variance"] == pytest.approx(192 * iid, rel=1e-9)
    assert est["inflation"] == pytest.approx(192, rel=1e-9)


def test_block_noise_ignores_unweighted_pixels():
    r = torch.zeros(1, 16, 16, 3, dtype=torch.float64)
    r[0, :8, :8] = 0.5
    w = torch.zeros(16, 16, dtype=torch.float64)
    w[:8, :8] = 1.0
    est = block_noise_variance(r, w, 8)
    assert est["blocks"] == 1 and est["iid_variance"] == pytest.approx(0.25)
    assert level_block(8, 0) == 8 and level_block(8, 2) == 2 and level_block(8, 5) == 1


def test_sun_above_horizon_bound_holds_for_any_step():
    t = lambda v: torch.tensor(float(v), dtype=torch.float64)  # noqa: E731
    state = CloudState(torch.zeros(1, 3, dtype=torch.float64), torch.tensor([0.3], dtype=torch.float64),
                       torch.tensor([1.0], dtype=torch.float64), t(0.8), t(0.99), t(30.0), t(30.0), t(120.0), t(0.0),
                       torch.zeros(2, dtype=torch.float64), t(1.0))
    p = FitParameters.for_state(("sun",), state, elevation_min=0.5)
    u = p.pack(state)
    assert float(p.unpack(u, state).sun_elevation_deg) == pytest.approx(30.0, abs=1e-9)
    for x in (-1e3, -5.0, 0.0, 5.0, 1e3):
        el = float(p.unpack(torch.tensor([x, 0.0], dtype=torch.float64), state).sun_elevation_deg)
        assert 0.5 <= el <= ELEV_MAX
    # the default (no bound) is the old map 89.5 tanh(u)
    q = FitParameters.for_state(("sun",), state)
    assert float(q.unpack(torch.tensor([0.3, 0.0], dtype=torch.float64), state).sun_elevation_deg) == \
        pytest.approx(ELEV_MAX * math.tanh(0.3), rel=1e-12)


def test_priors_follow_the_options():
    st = CloudState(torch.zeros(0, 3), torch.zeros(0), torch.zeros(0), torch.tensor(0.7), torch.tensor(0.999),
                    torch.tensor(30.0), torch.tensor(30.0), torch.tensor(0.0), torch.tensor(1.5), torch.zeros(2),
                    torch.tensor(1.0))
    ps = build_priors(FitOptions(), ("g", "albedo", "exposure"), st, "photo")
    assert [p.quantity for p in ps] == ["g", "log10_one_minus_albedo", "exposure_stops"]
    assert ps[2].mean == pytest.approx(1.5)
    assert build_priors(FitOptions(priors=False), ("g", "albedo"), st, "render") == []
    # a render's exposure is known: free only as the model-error gain, prior N(0, log2(1 + model_error))
    ps = build_priors(FitOptions(model_error=0.15), ("g", "albedo", "exposure"), st, "render")
    assert [p.quantity for p in ps] == ["g", "log10_one_minus_albedo", "exposure_stops"]
    assert ps[2].mean == 0.0 and ps[2].sigma == pytest.approx(math.log2(1.15))
    assert "exposure" in FitOptions(model_error=0.15).free_groups("render")
    assert "exposure" not in FitOptions().free_groups("render")  # off by default
    assert "exposure" not in FitOptions(priors=False, model_error=0.15).free_groups("render")
    assert float(Prior("log10_one_minus_albedo", -3.0, 0.5).residual(st)) == pytest.approx((-3.0 + 3.0) / 0.5, abs=1e-4)
    with pytest.raises(Exception, match="prior_g"):
        FitOptions(prior_g=[0.85, 0.0])


def test_photo_optical_thickness_prior():
    from cloudfit.fit.params import ball_kernel_chord
    from cloudfit.fit.priors import log10_ball_optical_thickness

    d = torch.tensor([2.0, 0.5], dtype=torch.float64, requires_grad=True)
    r = torch.tensor([0.3, 0.6], dtype=torch.float64)
    st = CloudState(torch.zeros(2, 3, dtype=torch.float64), r, d, torch.tensor(0.85), torch.tensor(0.999),
                    torch.tensor(30.0), torch.tensor(30.0), torch.tensor(0.0), torch.tensor(1.5), torch.zeros(2),
                    torch.tensor(1.0))
    # the radius^2-weighted mean of log10(extinction x density x radius x chord) through each centre
    taus = [30.0 * 2.0 * 0.3 * ball_kernel_chord(), 30.0 * 0.5 * 0.6 * ball_kernel_chord()]
    expected = (0.09 * math.log10(taus[0]) + 0.36 * math.log10(taus[1])) / 0.45
    assert float(log10_ball_optical_thickness(st).detach()) == pytest.approx(expected, rel=1e-12)
    torch.autograd.gradcheck(lambda dd: log10_ball_optical_thickness(
        CloudState(**{**st.__dict__, "densities": dd})), (d,))
    free = ("centres", "radii", "densities", "g", "exposure")
    on = FitOptions(prior_photo_optical_thickness=[1.3, 0.4])
    ps = build_priors(on, free, st, "photo")
    tau_prior = next(p for p in ps if p.quantity == "log10_ball_optical_thickness")
    assert (tau_prior.mean, tau_prior.sigma) == (1.3, 0.4)
    assert float(tau_prior.residual(st).detach()) == pytest.approx((expected - 1.3) / 0.4, rel=1e-12)
    assert "log10_ball_optical_thickness" not in [p.quantity for p in build_priors(on, free, st, "render")]
    # off by default (sigma 0)
    assert "log10_ball_optical_thickness" not in [p.quantity for p in build_priors(FitOptions(), free, st, "photo")]
    with pytest.raises(Exception, match="prior_photo_optical_thickness"):
        FitOptions(prior_photo_optical_thickness=[1.3, -1.0])


def _tiny():
    return render_scene_target(random_cloud_scene(2, n_balls=2, size=24, resolution=16), name="tiny2")


def test_a_narrow_prior_pins_g_and_is_reported_as_the_prior():
    """With prior sigma 0.002 around 0.5 (truth 0.727) the fit keeps g at 0.5, its sigma is at most
    the prior's, and the report says the image did not determine it; with sigma 10 the image
    decides: g moves towards the truth and the information fraction is ~1."""
    t = _tiny()
    base = dict(levels=1, iters=[25, 10], max_balls=4, model="scene", g_init=0.5, checkpoint_every=0)
    narrow_free = fit(t, FitOptions(prior_g=[0.5, 0.002], hold_g_below_information=0.0, **base), progress=False)
    assert abs(float(narrow_free.state.g) - 0.5) < 0.005 and float(narrow_free.state.g) != 0.5
    assert narrow_free.uncertainty["g"]["sigma"] <= 0.0021
    det = narrow_free.uncertainty["_meta"]["determination"]["g"]
    assert det["information_fraction"] < 0.5 and "not determined" in det["statement"] and "held" not in det
    # by default such a g is held at the prior's mean in the last stage, and said to be
    narrow = fit(t, FitOptions(prior_g=[0.5, 0.002], **base), progress=False)
    assert float(narrow.state.g) == pytest.approx(0.5, abs=1e-7) and narrow.info["g_hold"]["held"]
    assert narrow.info["g_hold"]["information_fraction"] < 0.5 and "g" not in narrow.params.free
    det = narrow.uncertainty["_meta"]["determination"]["g"]
    assert det["held"] and "held at the prior's mean" in det["statement"]
    assert 0.0 < narrow.uncertainty["g"]["sigma"] <= 0.0021  # the posterior at the held value, with the prior
    wide = fit(t, FitOptions(prior_g=[0.5, 10.0], **base), progress=False)
    det = wide.uncertainty["_meta"]["determination"]["g"]
    assert det["information_fraction"] > 0.99 and det["statement"] == "determined by the image"
    assert not wide.info["g_hold"]["held"] and wide.info["g_hold"]["information_fraction"] > 0.9
    assert abs(float(wide.state.g) - t.truth["g"]) < abs(0.5 - t.truth["g"]) - 0.1
    # the posterior sigma with a prior never exceeds the image-only one
    assert wide.uncertainty["g"]["sigma"] <= wide.uncertainty["g"]["sigma_image_only"] * (1 + 1e-9)
    assert math.isfinite(wide.uncertainty["optical_thickness"]["value"])
    assert -1.0 <= wide.uncertainty["_meta"]["correlations"]["g~density_scale_log"] <= 1.0


def test_prior_conflict_is_the_pull_in_sigmas_of_what_noise_could_do():
    from cloudfit.fit.uncertainty import prior_conflict

    # linear-Gaussian check: prior N(0, 1), one observation y = q + e, e ~ N(0, s^2): the posterior
    # mean is y / (1 + s^2), its variance s^2 / (1 + s^2); y's marginal variance is 1 + s^2, so the
    # posterior mean's is 1 / (1 + s^2) = 1 - var_post, and z = y / sqrt(1 + s^2) exactly
    for s2, y in ((0.25, 1.3), (4.0, -3.0)):
        post_mean, post_var = y / (1 + s2), s2 / (1 + s2)
        assert abs(prior_conflict(post_mean, 0.0, 1.0, post_var) - y / math.sqrt(1 + s2)) < 1e-12
    # a quantity the image left where the prior put it is in no conflict
    assert prior_conflict(0.85, 0.85, 0.05, 0.05 ** 2) == 0.0
    # z over many draws from the model itself: unit variance (coverage of |z| <= 2 about 95 %)
    rng = np.random.default_rng(0)
    q = rng.standard_normal(20000)
    y = q + 0.7 * rng.standard_normal(q.size)
    z = prior_conflict(y / (1 + 0.49), 0.0, 1.0, 0.49 / 1.49)
    assert abs(float(np.std(z)) - 1.0) < 0.02 and abs(float(np.mean(np.abs(z) <= 2)) - 0.954) < 0.01


def test_the_reported_prior_conflict_is_the_fits_own_pull_and_is_stated_past_two_sigma():
    """g's truth is 0.68 on this scene and the image alone knows it to about 0.13 (one sigma): a
    prior at 0.5 +- 0.01 is pulled about 1.2 sigma of what noise could do, a prior at the truth not at
    all; the reported number is prior_conflict of the fit's own value and posterior sigma, and the
    sentence names a conflict exactly when |z| > 2. (From the alpha's density, x 1: from x 3, the
    default, this 24-px two-ball fit ends in another optimum where the pull is 0.3 sigma.)"""
    from cloudfit.fit.uncertainty import determination_statement, prior_conflict

    t = _tiny()
    zs = []
    for mean in (0.5, round(t.truth["g"], 3)):
        r = fit(t, FitOptions(prior_g=[mean, 0.01], g_init=mean, levels=1, iters=[25, 10], max_balls=4, model="scene",
                              checkpoint_every=0, init_thickness_starts=[1.0], hold_g_below_information=0.0),
                progress=False)
        det = r.uncertainty["_meta"]["determination"]["g"]
        z = det["prior_conflict_sigma"]
        expect = prior_conflict(float(r.state.g), mean, 0.01, r.uncertainty["g"]["sigma"] ** 2)
        assert abs(z - expect) < 1e-6 * max(1.0, abs(expect)), (z, expect)
        assert det["statement"] == determination_statement(det["information_fraction"], z, mean, 0.01)
        zs.append(z)
    assert 0.7 < zs[0] < 2.0 and abs(zs[1]) < 0.3, zs
    assert "conflict" not in determination_statement(0.95, 1.9, 0.85, 0.05)
    s = determination_statement(0.7, -2.7, 0.85, 0.05)
    assert s.startswith("partly determined") and "in conflict with its prior (0.85 +- 0.05)" in s and "below by 2.7" in s
    s = determination_statement(0.05, -13.0, 0.85, 0.05)  # moved far while the curvature says uninformed
    assert s.startswith("not determined by the image;") and "the value is the prior's" not in s and "below by 13.0" in s
    assert determination_statement(0.05, 0.3, 0.85, 0.05) == "not determined by the image: the value is the prior's"


def test_full_model_uncertainty_uses_exact_jacobians():
    """With discrete ordinates in the last stage the posterior's Jacobian is by double-vjp JVPs (the
    ordinates solve's backward is differentiable), with the solve tightened so that the adjoint
    check <v, J t> = <J^T v, t> holds to 1e-6; before, the check failed (2e-4 at the fit's GMRES
    tolerance) and the Jacobian fell back to central differences of an iterative solve."""
    from cloudfit.fit import FitOptions, fit, random_cloud_scene, render_scene_target

    sd = random_cloud_scene(2, n_balls=4, size=24, resolution=20, multiple_scattering="discrete_ordinates")
    sd["medium"].update(albedo=0.9995, g=0.85)
    sd["render"].update(sky_elements=6, ordinates_n=2)
    res = fit(render_scene_target(sd), FitOptions(iters=[4, 4], levels=1, time_limit_s=0), progress=False)
    meta = res.uncertainty["_meta"]
    assert meta["jacobian_method"] == "double-vjp JVPs (exact)", meta["jacobian_method"]
    assert meta["bridge_stats"]["adjoint_check"] < 1e-6


def test_model_shift_predicts_the_refit_with_the_check_model():
    """The model-error check: a fit with ordinates n = 2 reports g's linearised move were its model
    n = 6 (-Cov J^T (r_6 - r_2) / s^2); refitting with n = 6 from the same start moves g by that
    much (the same balls: only g is free, so the two optima differ by the model alone). Measured:
    predicted -0.0107, refit -0.0133. sigma is the posterior's and the shift in quadrature; a fit
    whose model is already n = 6 reports no shift."""
    sd = random_cloud_scene(2, n_balls=3, size=24, resolution=16, multiple_scattering="discrete_ordinates")
    sd["medium"].update(albedo=0.999, g=0.85)
    # the bilinear sweep: with the quadratic one n = 2 and n = 6 agree so well on this tiny cloud that
    # the refit moves g by only 0.004, too little to test the prediction against
    sd["render"].update(sky_elements=6, ordinates_n=6, ordinates_interpolation="linear")
    t = render_scene_target(sd, name="tiny3")
    base = dict(levels=1, iters=[0, 30], max_balls=6, time_limit_s=0, checkpoint_every=0, free=["g"], solver="lm",
                ms_method="discrete_ordinates", uncertainty_params="all", priors=False, grow=False, prune=False)
    coarse = fit(t, FitOptions(ordinates_n=2, uncertainty_model_check_n=6, uncertainty_model_check_grid=1, **base),
                 progress=False)
    fine = fit(t, FitOptions(ordinates_n=6, uncertainty_model_check_grid=1, **base), progress=False)
    u = coarse.uncertainty["g"]
    moved = float(fine.state.g) - float(coarse.state.g)
    assert abs(moved) > 0.005, moved  # the two models disagree enough to test the prediction
    assert u["model_shift"] * moved > 0 and abs(u["model_shift"] - moved) < 0.35 * abs(moved), (u["model_shift"], moved)
    assert u["sigma"] == pytest.approx(math.hypot(u["sigma_laplace"], u["model_shift"]), rel=1e-12)
    assert coarse.uncertainty["_meta"]["model_check"]["model"] == "discrete_ordinates n = 6, ms_downsample 2"
    assert "model_shift" not in fine.uncertainty["g"] and "model_check" not in fine.uncertainty["_meta"]


def test_model_check_refines_the_solve_grid_and_the_directions():
    """The check model is ordinates at uncertainty_model_check_n on a grid uncertainty_model_check_grid
    times finer (at least the density's own); no check where the fit's model is already that."""
    from cloudfit.fit.setup import model_check_name, model_check_settings
    from forward.lights import ConstantSky
    from forward.render import RenderSettings

    sky = ConstantSky(torch.tensor([0.05, 0.08, 0.15]))
    fit_model = RenderSettings(multiple_scattering="discrete_ordinates", ordinates_n=4, sky_elements=6, ms_downsample=2)
    check = model_check_settings(fit_model, FitOptions(), sky)
    assert (check.multiple_scattering, check.ordinates_n, check.ms_downsample) == ("discrete_ordinates", 6, 1)
    assert model_check_name(check) == "discrete_ordinates n = 6, ms_downsample 1"
    same_grid = model_check_settings(fit_model, FitOptions(uncertainty_model_check_grid=1), sky)
    assert (same_grid.ordinates_n, same_grid.ms_downsample) == (6, 2)
    coarse = model_check_settings(dataclasses.replace(fit_model, ms_downsample=4), FitOptions(), sky)
    assert coarse.ms_downsample == 2
    wide = model_check_settings(dataclasses.replace(fit_model, ordinates_n=8), FitOptions(), sky)
    assert (wide.ordinates_n, wide.ms_downsample) == (8, 1)  # never coarser in angle than the fit
    finest = dataclasses.replace(fit_model, ordinates_n=6, ms_downsample=1)
    assert model_check_settings(finest, FitOptions(), sky) is None
    assert model_check_settings(fit_model, FitOptions(uncertainty_model_check_n=0), sky) is None


def test_g_undetermined_where_the_free_stage_ends_reruns_the_stage_with_g_held(monkeypatch):
    """The last stage's start found g determined, its end (at the g it moved to) not: the stage runs
    again from its start with g held at the prior's mean, once. The information fractions are
    forced (0.9 at the start, 0.1 at the end) by wrapping the posterior; the control flow, the held
    value, the report and the rerun's iterations are real."""
    import cloudfit.fit.evaluate as evaluate
    import cloudfit.fit.g_hold as g_hold

    real = g_hold.uncertainties
    calls = []

    def forced(*a, **k):
        out = real(*a, **k)
        calls.append(len(calls))
        if len(calls) <= 2 and "g" in out["_meta"].get("determination", {}):
            out["_meta"]["determination"]["g"]["information_fraction"] = 0.9 if len(calls) == 1 else 0.1
        return out

    monkeypatch.setattr(g_hold, "uncertainties", forced)  # the hold's checks
    monkeypatch.setattr(evaluate, "uncertainties", forced)  # the final posterior
    t = _tiny()
    opts = FitOptions(prior_g=[0.6, 0.05], g_init=0.6, levels=1, iters=[10, 8], max_balls=4, model="scene",
                      checkpoint_every=0)
    r = fit(t, opts, progress=False)
    hold = r.info["g_hold"]
    assert hold["held"] and hold["decided_at"] == "end" and hold["information_fraction"] == 0.1
    assert hold["information_fraction_at_start"] == 0.9 and hold["g_at_end_of_free_stage"] != 0.6
    assert float(r.state.g) == pytest.approx(0.6, abs=1e-7) and "g" not in r.params.free
    assert [s["action"] for s in r.structure].count("g held (rerun)") == 1
    assert len(r.history) == 10 + 2 * 8  # the last stage twice
    assert len(calls) == 3  # start, end, final posterior: no second rerun
    det = r.uncertainty["_meta"]["determination"]["g"]
    assert det["held"] and "where a pass with g free ended" in det["statement"]


def test_a_model_check_over_the_memory_budget_is_skipped_and_the_posterior_kept(monkeypatch):
    """The check's finer solve (n = 6 on the density's own grid) over the budget: the fit still
    reports the posterior's sigmas, without a model shift, and says the check was skipped. Only the
    check's solve (72 directions) is refused; the fit's own (n = 2, 8 directions) is not."""
    import forward.budget as budget

    real = budget.check_memory

    def refuse_the_check(estimate_bytes, what, setting):
        if "x 72 directions" in what:
            raise budget.MemoryBudgetError(f"{what}: refused by the test")
        return real(estimate_bytes, what, setting)

    monkeypatch.setattr(budget, "check_memory", refuse_the_check)
    sd = random_cloud_scene(2, n_balls=2, size=24, resolution=16, multiple_scattering="discrete_ordinates")
    sd["render"].update(sky_elements=6, ordinates_n=2)
    t = render_scene_target(sd, name="tiny_check")
    r = fit(t, FitOptions(levels=1, iters=[0, 5], max_balls=4, free=["g"], ms_method="discrete_ordinates",
                          ordinates_n=2, checkpoint_every=0, grow=False, prune=False, hold_g_below_information=0.0),
            progress=False)
    g = r.uncertainty["g"]
    assert math.isfinite(g["sigma"]) and g["sigma"] > 0 and "model_shift" not in g
    check = r.uncertainty["_meta"]["model_check"]
    assert check["error"].startswith("model check skipped: MemoryBudgetError") and "refused by the test" in check["error"]
    assert "model check skipped" in r.summary()  # the user is told the sigmas lack the model's error
    assert r.info["final_model"]["ordinates_interpolation"] == "quadratic" and r.info["final_model"]["ms_downsample"] == 2
