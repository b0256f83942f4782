"""cloudfit fit: a tiny recovery, valid unconstrained maps, clear statuses for NaN / divergence / no
cloud, checkpoint + resume ending where an uninterrupted fit ends, outputs, and bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from cloudfit.errors import CloudfitInputError
from cloudfit.fit import FitOptions, FitStatus, fit, load_target, render_scene_target
from cloudfit.fit.params import G_MAX, CloudState, FitParameters
from cloudfit.fit.targets import Target, random_cloud_scene

PHOTOS = Path(__file__).resolve().parents[1].parent / "shared" / "photos"


def tiny_target(seed=2, n=3, size=24, res=20):
    return render_scene_target(random_cloud_scene(seed, n_balls=n, size=size, resolution=res), name=f"tiny{seed}")


def assert_kill_resume_matches(target, opts, run_dir, ref, stop_after: int):
    """A fit with ``opts`` killed after ``stop_after`` iterations (checkpoints in ``run_dir``) and
    resumed ends where the uninterrupted fit ``ref`` ended: same iterations, balls and parameters."""
    killed = fit(target, opts, outdir=run_dir, progress=False, stop_after=stop_after)
    assert len(killed.history) < len(ref.history)
    resumed = fit(target, opts, outdir=run_dir, resume=True, progress=False)
    assert resumed.iterations == ref.iterations and resumed.num_balls == ref.num_balls
    for k in ("centres", "radii", "densities", "g", "albedo"):
        np.testing.assert_allclose(getattr(resumed.state, k).numpy(), getattr(ref.state, k).numpy(), rtol=1e-7, atol=1e-9)


def quick(**kw):
    # model = scene: the tiny targets' own renderer (single scattering), so these test the mechanics
    base = dict(levels=1, iters=[10, 15], checkpoint_every=4, uncertainty=False, max_balls=8, model="scene")
    base.update(kw)
    return FitOptions(**base)


@pytest.fixture(scope="module", autouse=True)
def _threads():
    torch.set_num_threads(1)


def test_tiny_synthetic_recovery():
    target = tiny_target(2, n=3, size=32, res=24)
    # g starts far from the truth (0.727), so the g check below fails if g does not move
    opts = FitOptions(levels=1, iters=[40, 12], lr=0.05, max_balls=8, uncertainty=True, g_init=0.4,
                      model="scene", priors=False, albedo_init=0.95)  # adam, then lm; the target's renderer, no prior
    res = fit(target, opts, progress=False)
    assert res.success, res.message
    first = res.history[0]["loss"]
    assert res.loss < 0.1 * first
    assert res.metrics["image_rel_rmse"] < 0.03
    assert 1 <= res.num_balls <= 8
    assert math.isfinite(res.uncertainty["g"]["sigma"])
    # g closes at least 80 % of its starting gap (0.327; measured: 96 %, g 0.4 -> 0.739): a g that stays
    # at 0.4, or moves only part of the way, fails
    g, truth = float(res.state.g), target.truth["g"]
    gap0 = abs(0.4 - truth)
    assert gap0 > 0.3
    assert abs(g - truth) < 0.2 * gap0, (g, truth)


def test_unconstrained_maps_keep_parameters_valid():
    t = lambda v: torch.tensor(float(v), dtype=torch.float64)  # noqa: E731
    state = CloudState(torch.tensor([[0.0, 0.0, 1.5], [0.3, 0.1, 1.6]], dtype=torch.float64),
                       torch.tensor([0.4, 0.2], dtype=torch.float64), torch.tensor([1.0, 0.5], dtype=torch.float64),
                       t(0.8), t(0.95), t(30.0), t(40.0), t(250.0), t(0.5), torch.tensor([0.1, -0.2], dtype=torch.float64),
                       t(1.2))
    groups = ("centres", "radii", "densities", "g", "albedo", "extinction", "sun", "exposure", "white_balance", "sky_scale")
    p = FitParameters.for_state(groups, state)
    u = p.pack(state)
    back = p.unpack(u, state)
    for k in ("centres", "radii", "densities", "g", "albedo", "extinction_scale", "sun_elevation_deg",
              "sun_azimuth_deg", "exposure_stops", "white_balance", "sky_scale"):
        np.testing.assert_allclose(getattr(back, k).numpy(), getattr(state, k).numpy(), rtol=1e-9, atol=1e-9)
    rng = np.random.default_rng(0)
    for scale in (1.0, 30.0, 1e3):
        s = p.unpack(torch.as_tensor(rng.standard_normal(u.numel()) * scale), state)
        assert bool((s.radii > 0).all()) and bool((s.densities >= 0).all())
        assert abs(float(s.g)) <= G_MAX and 0.0 <= float(s.albedo) <= 1.0
        assert float(s.extinction_scale) >= 0.0 and abs(float(s.sun_elevation_deg)) < 90.0
        assert float(s.sky_scale) >= 0.0
        assert all(bool(torch.isfinite(getattr(s, k)).all()) for k in ("centres", "g", "albedo", "sun_azimuth_deg"))
    with pytest.raises(ValueError):
        FitParameters(("centres", "colour"), 2)


def test_no_cloud_target_gives_clear_status(tmp_path):
    img = np.broadcast_to(np.array([0.01, 0.015, 0.03]), (24, 24, 3)).copy()
    target = Target(img, np.zeros((24, 24), bool), np.ones((24, 24)), "photo", "empty-sky")
    res = fit(target, quick(), outdir=tmp_path, progress=False)
    assert res.status is FitStatus.no_cloud and not res.success
    assert "no cloud" in res.message and res.status.exit_code == 3
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["status"] == "no_cloud" and "nothing to fit" in rep["message"]


def test_nan_gives_clear_status(monkeypatch):
    from cloudfit.fit import params as params_mod

    target = tiny_target()
    orig = params_mod.SceneModel.render
    calls = {"n": 0}

    def bad_render(self, *a, **k):
        img, alpha, out = orig(self, *a, **k)
        calls["n"] += 1
        if calls["n"] > 6:
            img = img * float("nan")
        return img, alpha, out

    monkeypatch.setattr(params_mod.SceneModel, "render", bad_render)
    res = fit(target, quick(prune=False, grow=False), progress=False)
    assert res.status is FitStatus.nan
    assert "NaN" in res.message and "iteration" in res.message
    assert res.state is not None and bool(torch.isfinite(res.state.centres).all())


def test_divergence_gives_clear_status():
    target = tiny_target()
    res = fit(target, quick(lr=50.0, lr_decay=1.0, divergence_factor=1.5, prune=False, grow=False), progress=False)
    assert res.status is FitStatus.diverged, res.message
    assert "diverged" in res.message
    assert math.isfinite(res.loss)


@pytest.mark.parametrize("solver", ["adam", "lm"])
def test_resume_ends_where_uninterrupted_fit_ends(tmp_path, solver):
    target = tiny_target(4, n=3, size=20, res=16)
    opts = quick(solver=solver, final_solver=solver, iters=[6, 8] if solver == "adam" else [3, 4], checkpoint_every=2)
    ref = fit(target, opts, outdir=tmp_path / "ref", progress=False)
    killed = fit(target, opts, outdir=tmp_path / "run", progress=False, stop_after=5 if solver == "adam" else 4)
    assert len(killed.history) < len(ref.history)
    assert (tmp_path / "run" / "checkpoint.pt").is_file()
    with pytest.raises(CloudfitInputError, match="another fit"):
        fit(target, quick(lr=0.01), outdir=tmp_path / "run", resume=True, progress=False)
    resumed = fit(target, opts, outdir=tmp_path / "run", resume=True, progress=False)
    assert resumed.status == ref.status
    assert resumed.iterations == ref.iterations
    assert resumed.num_balls == ref.num_balls
    for k in ("centres", "radii", "densities", "g", "albedo"):
        np.testing.assert_allclose(getattr(resumed.state, k).numpy(), getattr(ref.state, k).numpy(), rtol=1e-7, atol=1e-9)
    assert resumed.loss == pytest.approx(ref.loss, rel=1e-7)
    assert not (tmp_path / "run" / "checkpoint.pt").exists()  # removed once the fit is complete


def test_final_structure_rounds_grow_at_full_size_and_resume(tmp_path):
    """``final_structure_rounds``: after the full-size stage a prune/grow round at full size, and the
    stage again from the changed balls; a fit killed in that second pass resumes to the same end."""
    target = tiny_target(3, n=6, size=32, res=24)
    opts = quick(iters=[8, 8], max_balls=12, final_structure_rounds=1)
    plain = fit(target, quick(iters=[8, 8], max_balls=12), progress=False)
    assert "final_structure_rounds" not in plain.info  # off by default: no extra evaluation, no record
    ref = fit(target, opts, outdir=tmp_path / "ref", progress=False)
    last = [e for e in ref.structure if e["stage"] == 1 and e["action"] in ("prune", "grow")]
    assert last, ref.structure  # the round at full size changed the balls (measured: 2 -> 1 -> 2)
    assert ref.iterations == plain.iterations + 8 == 24
    rec = ref.info["final_structure_rounds"]
    assert rec["done"] == 1 and rec["best"]["pass_index"] == 1  # the second pass fitted better here
    assert [h["stage"] for h in ref.history[-16:]] == [1] * 16
    assert_kill_resume_matches(target, opts, tmp_path / "run", ref, stop_after=20)


def test_final_structure_rounds_keep_the_best_pass():
    """Where the passes after the rounds end with a higher image loss than the first (measured on
    this target: 3.377e-4, then 3.401e-4 and 3.380e-4 with a fifth ball), the first pass's cloud is
    the result, the same as without the rounds."""
    target = tiny_target(5, n=6, size=32, res=24)
    plain = fit(target, quick(iters=[8, 8], max_balls=12), progress=False)
    res = fit(target, quick(iters=[8, 8], max_balls=12, final_structure_rounds=2), progress=False)
    rec = res.info["final_structure_rounds"]
    assert rec["done"] == 2 and len(rec["passes"]) == 3 and rec["best"]["pass_index"] == 0
    assert "state" not in rec["best"]
    assert any(e["action"] == "kept an earlier pass" for e in res.structure)
    assert res.num_balls == plain.num_balls
    for k in ("centres", "radii", "densities", "g", "albedo"):
        np.testing.assert_allclose(getattr(res.state, k).numpy(), getattr(plain.state, k).numpy(), rtol=1e-9, atol=1e-12)
    assert res.loss == pytest.approx(plain.loss, rel=1e-9)


def test_cli_render_target_outputs(tmp_path):
    """cloudfit render -> cloudfit fit TARGET --scene -> fitted_scene.toml renders again."""
    import tomli_w

    from cloudfit.cli import main
    from cloudfit.scene import build_scene, load_scene

    scene = random_cloud_scene(6, n_balls=3, size=24, resolution=16)
    (tmp_path / "truth.toml").write_text(tomli_w.dumps(scene))
    assert main(["render", str(tmp_path / "truth.toml"), "-o", str(tmp_path / "t.exr")]) == 0
    out = tmp_path / "out"
    rc = main(["fit", str(tmp_path / "t.exr"), "--scene", str(tmp_path / "truth.toml"), "-o", str(out),
               "--iters", "4,6", "--quiet", "--set", "checkpoint_every=3", "--set", "model=scene"])
    assert rc == 0
    for name in ("fitted_scene.toml", "fit.exr", "fit.png", "side_by_side.png", "convergence.png", "report.json"):
        assert (out / name).is_file(), name
    rep = json.loads((out / "report.json").read_text())
    assert rep["status"] in ("max_iterations", "converged") and rep["message"]
    assert "g" in rep["parameters"] and "sigma" in rep["parameters"]["g"]
    assert rep["iterations"] == 10 and rep["balls"] >= 1
    st = build_scene(load_scene(out / "fitted_scene.toml"))
    assert st.metaballs[0].shape[0] == rep["balls"]


def test_bad_input_errors(tmp_path):
    from cloudfit.cli import main

    with pytest.raises(CloudfitInputError, match="unknown fit option"):
        FitOptions.from_dict({"learning_rate": 0.1})
    with pytest.raises(CloudfitInputError, match="least-squares"):
        FitOptions(solver="lm", loss={"ssim": 1.0})
    with pytest.raises(CloudfitInputError, match="iters"):
        FitOptions(levels=2, iters=[10])
    with pytest.raises(CloudfitInputError, match="unknown parameter group"):
        FitOptions(free=["centres", "colour"])
    with pytest.raises(CloudfitInputError, match="not found"):
        load_target(tmp_path / "missing.png")
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(CloudfitInputError, match="unsupported"):
        load_target(tmp_path / "x.txt")
    from PIL import Image

    Image.fromarray(np.full((16, 16, 3), 128, np.uint8)).save(tmp_path / "grey.png")
    with pytest.raises(CloudfitInputError, match="needs its scene"):
        load_target(tmp_path / "grey.png", kind="render")
    with pytest.raises(CloudfitInputError, match="mask file not found"):
        load_target(tmp_path / "grey.png", mask=tmp_path / "nomask.png")
    assert main(["fit", str(tmp_path / "missing.jpg"), "-o", str(tmp_path / "o")]) == 2
    assert main(["fit", "--set", "nonsense=1", "-o", str(tmp_path / "o")]) == 2


@pytest.mark.skipif(not (PHOTOS / "ccsn_Cu-N091.jpg").is_file(), reason="shared photos not present")
def test_photo_target_mask_and_override(tmp_path):
    t = load_target(PHOTOS / "ccsn_Cu-N091.jpg")
    assert t.kind == "photo" and max(t.width, t.height) <= 128
    assert 0.02 < t.cloud_fraction < 0.9 and t.background is not None
    assert not t.exposure_known
    from PIL import Image

    m = np.zeros((40, 40), np.uint8)
    m[10:30, 10:30] = 255
    m[:, :5] = 128
    Image.fromarray(m).save(tmp_path / "mask.png")
    t2 = load_target(PHOTOS / "ccsn_Cu-N091.jpg", mask=tmp_path / "mask.png")
    assert t2.info["mask"]["method"].startswith("mask file")
    assert (t2.weight == 0).any() and t2.cloud.any()


def test_fitting_docs_list_every_option():
    """docs/fitting.md's option table is generated from FitOptions (``python -m cloudfit.config_docs``)."""
    from pathlib import Path

    from cloudfit.config_docs import options_table
    from cloudfit.fit.options import FitOptions

    doc = (Path(__file__).resolve().parents[1] / "docs" / "fitting.md").read_text()
    assert options_table().strip() in doc, "regenerate the option table of docs/fitting.md: python -m cloudfit.config_docs"
    assert all(f"| `{name}` |" in doc for name in FitOptions.model_fields)


def test_photo_render_settings_follow_the_options():
    from cloudfit.fit import FitOptions, build_model
    from cloudfit.fit.targets import Target

    img = np.full((16, 16, 3), 0.1, np.float32)
    img[5:11, 5:11] = 0.8
    cloud = np.zeros((16, 16), bool)
    cloud[5:11, 5:11] = True
    t = Target(image=img, cloud=cloud, weight=np.ones((16, 16), np.float32), kind="photo", path="synthetic.png",
               background=img * ~cloud[..., None], exposure_known=False)
    model, _, _ = build_model(t, FitOptions())  # the full model by default
    assert model.settings.multiple_scattering == "discrete_ordinates" and model.settings.sky_elements == 6
    assert model.settings.ordinates_n == 2
    model, _, _ = build_model(t, FitOptions(ms_method="diffusion", sky_elements=14))
    assert model.settings.multiple_scattering == "diffusion" and model.settings.sky_elements == 14
    model, _, _ = build_model(t, FitOptions(model="single"))
    assert model.settings.multiple_scattering == "none" and model.settings.sky_elements == 0
    with pytest.raises(Exception, match="ms_method"):
        FitOptions(ms_method="all")
    with pytest.raises(Exception, match="sky_elements"):
        FitOptions(sky_elements=7)


def test_poor_fit_gives_clear_status():
    """A fit whose cloud pixels stay unexplained (here: a threshold no fit can meet) ends with status
    poor_fit, a message saying what was measured and what to do, and a non-zero exit code; the
    default threshold leaves a good fit alone."""
    target = tiny_target(2, n=2, size=24, res=16)
    bad = fit(target, quick(poor_fit_rmse=1e-6), progress=False)
    assert bad.status == FitStatus.poor_fit and bad.status.exit_code != 0
    assert "cloud relative RMSE" in bad.message and "--mask" in bad.message
    assert bad.state is not None and bad.metrics["cloud_rel_rmse"] > 1e-6
    good = fit(target, quick(), progress=False)
    assert good.status != FitStatus.poor_fit and good.metrics["cloud_rel_rmse"] < 0.5


def test_albedo_bound():
    """A fitted albedo stays within [albedo_min, 1) whatever the optimiser does, and an initial
    albedo below the bound is refused with a message naming both options."""
    target = tiny_target(2, n=2, size=16, res=12)
    state = CloudState(torch.zeros(1, 3, dtype=torch.float64), torch.ones(1, dtype=torch.float64) * 0.3,
                       torch.ones(1, dtype=torch.float64), torch.tensor(0.7, dtype=torch.float64),
                       torch.tensor(0.95, dtype=torch.float64), torch.tensor(30.0, dtype=torch.float64),
                       torch.tensor(30.0, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64),
                       torch.tensor(0.0, dtype=torch.float64), torch.zeros(2, dtype=torch.float64),
                       torch.tensor(1.0, dtype=torch.float64))
    params = FitParameters.for_state(("albedo",), state, albedo_min=0.9)
    for x in (-50.0, -3.0, 0.0, 3.0, 50.0):
        a = float(params.unpack(torch.tensor([x], dtype=torch.float64), state).albedo)
        assert 0.9 <= a < 1.0 + 1e-12
    with pytest.raises(CloudfitInputError, match="albedo_min"):
        fit(target, quick(albedo_init=0.85, albedo_min=0.9), progress=False)


def test_default_time_limit_and_zero_means_none():
    """A fit stops by default after 15 minutes (one ran 16 minutes with no limit); 0 switches it off."""
    from cloudfit.fit.options import FitOptions

    assert FitOptions().time_limit_s == 900.0
    assert FitOptions(time_limit_s=0).validate().time_limit_s == 0
    with pytest.raises(CloudfitInputError):
        FitOptions(time_limit_s=-1).validate()


def test_fit_removes_temporary_checkpoints_of_a_killed_fit(tmp_path):
    """A fit killed while writing its checkpoint leaves .checkpoint.pt.*.pt: the next fit into the same
    directory removes them (they are the fit's own)."""
    run = tmp_path / "run"
    run.mkdir()
    stale = run / ".checkpoint.pt.x7k2.pt"
    stale.write_bytes(b"partial")
    fit(tiny_target(), quick(iters=[2, 2]), outdir=run, progress=False)
    assert not stale.exists()


def test_final_ms_method_auto_is_chosen_once_and_kept_on_resume(tmp_path):
    # model = full with final_ms_method = auto: forward/auto.py chooses the last stage's method once,
    # the report says what and why, and a fit killed in the last stage resumes with the same choice
    # to the same end
    target = tiny_target(4, n=3, size=20, res=16)
    opts = quick(model="full", final_ms_method="auto", tolerance=0.2, iters=[4, 6], checkpoint_every=2)
    ref = fit(target, opts, outdir=tmp_path / "ref", progress=False)
    choice = ref.info["final_ms_choice"]
    from forward.auto import candidates

    assert choice["chosen"] in [c[0] for c in candidates()]
    assert choice["met"] == (choice["estimated_error"][choice["chosen"]] <= 0.2)
    killed = fit(target, opts, outdir=tmp_path / "run", progress=False, stop_after=8)
    assert len(killed.history) < len(ref.history)
    resumed = fit(target, opts, outdir=tmp_path / "run", resume=True, progress=False)
    same = lambda c: {k: v for k, v in c.items() if k != "seconds"}  # noqa: E731 (the killed run chose on its own)
    assert same(resumed.info["final_ms_choice"]) == same(choice)
    assert same(killed.info["final_ms_choice"]) == same(choice)
    assert resumed.loss == pytest.approx(ref.loss, rel=1e-6)


def test_photo_sky_light_on_the_cloud_is_not_scaled_by_the_exposure():
    # a photo's sky (the light that the cloud scatters from it too) is already in the image's units:
    # the exposure and white balance scale only the sun's light; the sky part stays as rendered
    # (the bug this guards: the sky's light was multiplied by 2^exposure a second time, and the fits
    # went translucent, docs/fitting.md "Photos")
    from cloudfit.fit.params import sky_light_part
    from cloudfit.fit.setup import build_model, initial_state

    target = load_target(PHOTOS / "ccsn_Cu-N091.jpg", max_size=32, kind="photo")
    opts = FitOptions(max_balls=3)
    model, base, _ = build_model(target, opts)
    state, _, _ = initial_state(target, model, base, opts)
    assert model.background == "image" and model.settings.sky_elements > 0
    img0, _, out0 = model.render(state, target.width, target.height)
    brighter = state.__class__(**{**state.__dict__, "exposure_stops": state.exposure_stops + 1.0})
    img1, _, out1 = model.render(brighter, target.width, target.height)
    sky = sky_light_part(out0)
    sun = out0.radiance - out0.components["background"] - sky
    assert float(sky.abs().max()) > 0.01 * float(sun.abs().max())  # the sky part is there to be tested
    gain0 = 2.0 ** float(state.exposure_stops) * state.wb_gains()
    torch.testing.assert_close((img1 - img0).double(), (gain0 * sun).double(), rtol=1e-4, atol=1e-6)


def test_thickness_starts_go_on_from_the_lowest_first_stage_image_loss():
    """init_thickness_starts: the first stage runs from every start (the balls' densities x each
    scale); the fit goes on from the one with the lowest image loss, i.e. exactly as a one-start fit
    from that scale would (single scattering here: no warm-started solves, so equal to rounding)."""
    target = tiny_target(2, n=3, size=24, res=16)
    starts = [3.0, 1.0, 0.3]
    multi = fit(target, quick(init_thickness_starts=starts), progress=False)
    ts = multi.info["thickness_starts"]
    losses = [t["image_loss"] for t in ts["trials"]]
    assert [t["scale"] for t in ts["trials"]] == starts and all(math.isfinite(x) for x in losses)
    assert len(set(losses)) == 3  # the starts really differ
    assert ts["chosen"] == starts[int(np.argmin(losses))]
    assert ts["chosen"] != starts[0]  # measured: x 1 wins here, so the fit must take a probe's state
    assert any(s["action"] == "thickness start" for s in multi.structure)
    one = fit(target, quick(init_thickness_starts=[ts["chosen"]]), progress=False)
    assert "thickness_starts" not in one.info
    torch.testing.assert_close(multi.state.densities, one.state.densities, rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(multi.state.centres, one.state.centres, rtol=1e-6, atol=1e-9)
    with pytest.raises(Exception, match="init_thickness_starts"):
        FitOptions(init_thickness_starts=[1.0, 0.0])
    with pytest.raises(Exception, match="init_thickness_starts"):
        FitOptions(init_thickness_starts=[])


def test_max_balls_defaults_by_target_kind():
    assert FitOptions().max_balls_for("render") == 24
    assert FitOptions().max_balls_for("photo") == 48
    assert FitOptions(max_balls=5).max_balls_for("photo") == 5
    with pytest.raises(CloudfitInputError, match="max_balls"):
        FitOptions(max_balls=0)


@pytest.mark.skipif(not (PHOTOS / "ccsn_Cu-N083.jpg").is_file(), reason="shared photos not present")
def test_a_photo_packs_up_to_its_own_ball_cap():
    """Cu-N083 (four cumulus over half the frame) at 64 px needs more than 24 discs for 97 % of its
    cloud mask: the photo default packs 39, an explicit max_balls = 24 stops at 24 (32 at 57 px, the
    integer-factor size of before 2026-12-24)."""
    from cloudfit.fit.setup import build_model, initial_state

    target = load_target(PHOTOS / "ccsn_Cu-N083.jpg", max_size=64, kind="photo")
    model, base, _ = build_model(target, FitOptions())
    counts = [initial_state(target, model, base, opts)[2]["initial_balls"] for opts in (FitOptions(), FitOptions(max_balls=24))]
    assert counts == [39, 24]
