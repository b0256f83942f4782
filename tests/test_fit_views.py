"""Several views of one cloud: the [[camera]] scene format, the summed objective, the posterior with
one noise level per view, the 3-D density error, and the CLI end to end."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cloudfit.errors import CloudfitInputError
from cloudfit.fit import FitOptions, build_model, fit, initial_state
from cloudfit.fit.losses import Objective, build_levels
from cloudfit.fit.params import FitParameters
from cloudfit.fit.targets import random_cloud_scene
from cloudfit.fit.uncertainty import uncertainties
from cloudfit.fit.views import MultiViewObjective, density_volume_error, orbit_cameras, render_scene_views
from cloudfit.scene import parse_scene


@pytest.fixture(scope="module", autouse=True)
def _threads():
    torch.set_num_threads(1)


def _two_view_scene(size=16):
    sd = random_cloud_scene(3, n_balls=4, size=size, resolution=16)
    sd["camera"] = orbit_cameras(2, size=size, span_deg=90.0)
    return sd


def test_camera_array_parses_views_and_round_trips():
    sd = _two_view_scene()
    cfg = parse_scene(sd)
    assert cfg.num_views == 2 and cfg.camera == cfg.cameras[0]
    v1 = cfg.view(1)
    assert v1.num_views == 1 and v1.camera.position == pytest.approx(sd["camera"][1]["position"])
    again = parse_scene(cfg.to_dict())
    assert [c.position for c in again.cameras] == [c.position for c in cfg.cameras]
    single = parse_scene({**sd, "camera": sd["camera"][0]})
    assert single.num_views == 1 and "camera" in single.to_dict() and isinstance(single.to_dict()["camera"], dict)
    with pytest.raises(CloudfitInputError, match="no such view"):
        cfg.view(2)


def test_a_bad_second_camera_names_its_index():
    sd = _two_view_scene()
    sd["camera"][1]["look_at"] = list(sd["camera"][1]["position"])
    with pytest.raises(CloudfitInputError) as e:
        parse_scene(sd, file="s.toml")
    assert "camera[1].look_at" in str(e.value)
    sd["camera"] = []
    with pytest.raises(CloudfitInputError, match="empty camera array"):
        parse_scene(sd)


def test_multiview_loss_and_residuals_are_the_views_sums():
    views = render_scene_views(_two_view_scene())
    opts = FitOptions(model="single", priors=False)
    models = [build_model(v, opts)[0] for v in views]
    model, base, free = build_model(views[0], opts)
    state, _, _ = initial_state(views[0], model, base, opts)
    params = FitParameters.for_state(free, state)
    u = params.pack(state)
    objs = [Objective(m, params, state, build_levels(v.image, v.weight, v.cloud, 0, m.dtype)[0], {"l2": 1.0}, 16,
                      1e-3 if i == 0 else 0.0, u if i == 0 else None) for i, (m, v) in enumerate(zip(models, views, strict=True))]
    mv = MultiViewObjective(objs)
    u2 = u + 0.05
    total = float(mv.loss(u2))
    assert total == pytest.approx(float(objs[0].loss(u2)) + float(objs[1].loss(u2)), rel=1e-12)
    r = mv.residuals(u2)
    assert r.numel() == mv.num_residuals() == 2 * 16 * 16 * 3 + params.size
    assert float((r * r).sum()) == pytest.approx(total, rel=1e-6)
    assert mv.image_only_loss(u2) == pytest.approx(objs[0].image_only_loss(u2) + objs[1].image_only_loss(u2), rel=1e-12)


def test_the_same_view_twice_halves_the_posterior_variance():
    """Two identical views carry twice the information of one: with one noise level per view (the
    same here), every image-only sigma shrinks by sqrt(2) exactly."""
    views = render_scene_views(_two_view_scene())
    opts = FitOptions(model="single", priors=False, reg_weight=0.0)
    model, base, free = build_model(views[0], opts)
    state, _, _ = initial_state(views[0], model, base, opts)
    params = FitParameters.for_state(free, state)
    u = params.pack(state)
    data = build_levels(views[0].image, views[0].weight, views[0].cloud, 0, model.dtype)[0]

    def obj():
        return Objective(model, params, state, data, {"l2": 1.0}, 16, 0.0, None)

    one = uncertainties(obj(), u)
    two = uncertainties(MultiViewObjective([obj(), obj()]), u)
    for name in ("g", "albedo", "density_scale_log"):
        assert two[name]["sigma_image_only"] == pytest.approx(one[name]["sigma_image_only"] / math.sqrt(2), rel=1e-6)
        assert two[name]["value"] == pytest.approx(one[name]["value"], rel=1e-12)
    assert len(two["_meta"]["noise"]["views"]) == 2


def test_density_volume_error_is_zero_for_the_truth_and_counts_extinction():
    balls = ([[0.0, 0.0, 1.5], [0.4, 0.0, 1.6]], [0.5, 0.3], [1.0, 0.8])
    e = density_volume_error(balls, balls, 30.0, 30.0, resolution=32)
    assert e["rel_rmse"] == pytest.approx(0.0, abs=1e-12) and e["bias"] == pytest.approx(0.0, abs=1e-12)
    doubled = (balls[0], balls[1], [2.0, 1.6])
    assert density_volume_error(doubled, balls, 15.0, 30.0, resolution=32)["rel_rmse"] == pytest.approx(0.0, abs=1e-12)
    e2 = density_volume_error(doubled, balls, 30.0, 30.0, resolution=32)
    assert e2["rel_rmse"] == pytest.approx(1.0, rel=1e-9) and e2["bias"] == pytest.approx(1.0, rel=1e-9)
    e0 = density_volume_error(([], [], []), balls, 30.0, 30.0, resolution=32)
    assert e0["rel_rmse"] == pytest.approx(1.0) and e0["bias"] == pytest.approx(-1.0)


def test_cli_fits_two_views_and_writes_every_view(tmp_path):
    import tomli_w

    from cloudfit.cli import main
    from cloudfit.scene import load_scene

    sd = _two_view_scene()
    (tmp_path / "s.toml").write_text(tomli_w.dumps(sd))
    for i in range(2):
        assert main(["render", str(tmp_path / "s.toml"), "--view", str(i), "-o", str(tmp_path / f"v{i}.exr")]) == 0
    one = parse_scene({**sd, "camera": sd["camera"][1]})
    (tmp_path / "one.toml").write_text(tomli_w.dumps(one.to_dict()))
    assert main(["render", str(tmp_path / "one.toml"), "-o", str(tmp_path / "one.exr")]) == 0
    from cloudfit.imageio import read_exr

    assert np.array_equal(read_exr(tmp_path / "v1.exr")["RGB"], read_exr(tmp_path / "one.exr")["RGB"])
    out = tmp_path / "fit"
    rc = main(["fit", str(tmp_path / "v0.exr"), str(tmp_path / "v1.exr"), "--scene", str(tmp_path / "s.toml"),
               "-o", str(out), "--quiet", "--iters", "3,3", "--set", "model=single", "--set", "poor_fit_rmse=0"])
    assert rc == 0
    assert (out / "fit_view1.exr").is_file() and (out / "side_by_side_view1.png").is_file()
    fitted = load_scene(out / "fitted_scene.toml")
    assert fitted.num_views == 2
    import json

    rep = json.loads((out / "report.json").read_text())
    assert len(rep["info"]["views"]) == 2
    assert rep["metrics"]["cloud_rel_rmse"] == pytest.approx(max(v["cloud_rel_rmse"] for v in rep["info"]["views"]))


def test_cli_refuses_a_count_mismatch_in_one_line(tmp_path, capsys):
    import tomli_w

    from cloudfit.cli import main

    sd = _two_view_scene()
    (tmp_path / "s.toml").write_text(tomli_w.dumps(sd))
    assert main(["render", str(tmp_path / "s.toml"), "-o", str(tmp_path / "v0.exr")]) == 0
    rc = main(["fit", str(tmp_path / "v0.exr"), str(tmp_path / "v0.exr"), str(tmp_path / "v0.exr"),
               "--scene", str(tmp_path / "s.toml"), "-o", str(tmp_path / "fit"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "number of target images differs" in err[-1] and "2 camera(s)" in err[-1]


def test_two_views_fit_recovers_the_density_better_than_one():
    """A cloud of two balls side by side along view 0's line of sight: view 0 sees them as one
    silhouette, a second view at 90 deg separates them. Same model as the targets (a consistency
    check of the summed objective and of growing balls on the worst-fitted view, not an accuracy
    claim). Measured: 52 % density rel RMSE with view 0 alone, 20 % with both, from the visual hull's start
    or from view 0's disc packing alike (76 % and 20 % from
    the alpha's density x 1; x 3, the default start, lands view 0 alone in a better optimum)."""
    sd = random_cloud_scene(0, n_balls=1, size=32, resolution=20)
    sd["density"]["metaballs"] = [dict(centre=[0.0, -0.35, 1.55], radius=0.4, density=0.5),
                                  dict(centre=[0.0, 0.35, 1.55], radius=0.4, density=0.5)]
    sd["medium"].update(extinction_scale=6.0)
    sd["camera"] = orbit_cameras(2, size=32, span_deg=90.0, start_deg=-45.0)
    views = render_scene_views(sd)
    truth = ([b["centre"] for b in sd["density"]["metaballs"]], [0.4, 0.4], [0.5, 0.5])
    opts = FitOptions(model="single", priors=False, iters=[40, 40], levels=1, uncertainty=False, poor_fit_rmse=0,
                      free=["centres", "radii", "densities"], prune=False, max_balls=4, grow_min_px=1.0)
    errs = {}
    for n in (1, 2):
        r = fit(views[:n] if n > 1 else views[0], opts, progress=False)
        s = r.state
        errs[n] = density_volume_error((s.centres, s.radii, s.densities), truth, float(s.extinction_scale), 6.0, 32)
    assert errs[2]["rel_rmse"] < 0.35 < 0.45 < errs[1]["rel_rmse"], errs
    assert errs[1]["rel_rmse"] - errs[2]["rel_rmse"] > 0.2, errs


def test_three_views_raise_the_last_stage_angular_resolution():
    """final_ordinates_n unset: one view keeps ordinates_n in the last stage, three views get at
    least MULTIVIEW_FINAL_ORDINATES_N; an explicit final_ordinates_n and model = single win."""
    from cloudfit.fit.setup import MULTIVIEW_FINAL_ORDINATES_N, final_render_settings
    from forward.render import RenderSettings

    base = RenderSettings(multiple_scattering="discrete_ordinates", sky_elements=6, ordinates_n=2)
    assert final_render_settings(base, FitOptions(), 1).ordinates_n == 2
    assert final_render_settings(base, FitOptions(), 2).ordinates_n == 2
    assert final_render_settings(base, FitOptions(), 3).ordinates_n == MULTIVIEW_FINAL_ORDINATES_N == 4
    assert final_render_settings(base, FitOptions(final_ordinates_n=3), 5).ordinates_n == 3
    assert final_render_settings(RenderSettings(multiple_scattering="discrete_ordinates", ordinates_n=6),
                                 FitOptions(), 3).ordinates_n == 6
    assert final_render_settings(base, FitOptions(model="single"), 3) is base


def test_a_three_view_fit_reports_its_last_stage_model():
    """The driver passes its number of views to final_render_settings, and the report says which
    model the last stage used."""
    sd = random_cloud_scene(3, n_balls=4, size=20, resolution=16)
    sd["camera"] = orbit_cameras(3, size=20, span_deg=180.0)
    views = render_scene_views(sd)
    opts = FitOptions(iters=[2, 2], levels=1, uncertainty=False, poor_fit_rmse=0, grow=False, prune=False)
    r3 = fit(views, opts, progress=False)
    assert r3.status.name == "max_iterations"
    assert r3.info["final_model"] == dict(multiple_scattering="discrete_ordinates", ordinates_n=4,
                                          ordinates_interpolation="quadratic", ms_downsample=2, sky_elements=6)
    vis = r3.info["visibility"]  # how much of the fitted cloud the three views see (cloudfit.fit.visibility)
    assert vis["views"] == 3 and 0.0 <= vis["hidden_fraction"] <= 1.0 and vis["max_view_optical_depth"] > 0.0
    single = fit(views, opts.replace(model="single"), progress=False)
    assert single.info["final_model"] == dict(multiple_scattering="none", ordinates_n=None, ordinates_interpolation=None,
                                              ms_downsample=2, sky_elements=0)
