"""The fractal-detail round after the full-size stage (``FitOptions.detail_balls``,
``cloudfit.fit.structure.detail_round``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cloudfit.fit import FitOptions, fit
from cloudfit.fit.params import CloudState
from cloudfit.fit.structure import detail_round
from forward.metaballs import metaball_density

from test_fit import assert_kill_resume_matches, quick, tiny_target


@pytest.fixture(scope="module", autouse=True)
def _threads():
    torch.set_num_threads(1)


def _state(centres, radii, densities):
    d = torch.float64
    z = torch.tensor(0.0, dtype=d)
    return CloudState(torch.tensor(centres, dtype=d), torch.tensor(radii, dtype=d), torch.tensor(densities, dtype=d),
                      g=z + 0.85, albedo=z + 0.999, extinction_scale=z + 30.0, sun_elevation_deg=z + 40.0,
                      sun_azimuth_deg=z, exposure_stops=z, white_balance=torch.zeros(2, dtype=d), sky_scale=z + 1.0)


def test_detail_children_sit_on_the_fitted_surface():
    """The children are the requested number, their radii detail_radius_ratio x the mean radius
    (jitter +-30 %), their densities detail_density_ratio x the mean (+-10 %), and their centres on
    the parent's isosurface at 0.1 x the mean density: a lone ball's surface is a sphere of the
    Wyvill kernel's exact iso radius, and every child's centre lies between 0.125 of its radius
    inside and 0.375 outside it (plus the marching cubes' half voxel), inside the parent's support;
    the same seed gives the same children, another seed others."""
    st = _state([[0.0, 0.0, 1.0]], [0.5], [2.0])
    opts = FitOptions(detail_balls=40, detail_radius_ratio=0.3, detail_density_ratio=0.5)
    log: list = []
    new, added = detail_round(st, opts, 40, log, stage=2, seed=4)
    assert added == 40 and new.num_balls == 41 and log[-1]["action"] == "detail"
    torch.testing.assert_close(new.centres[:1], st.centres)  # the parents are untouched
    kids_c, kids_r, kids_d = new.centres[1:], new.radii[1:], new.densities[1:]
    assert float(kids_r.min()) >= 0.3 * 0.5 * 0.7 - 1e-12 and float(kids_r.max()) <= 0.3 * 0.5 * 1.3 + 1e-12
    assert float(kids_d.min()) >= 0.5 * 2.0 * 0.9 - 1e-12 and float(kids_d.max()) <= 0.5 * 2.0 * 1.1 + 1e-12
    # a lone ball of density 2: the surface where 2 f(r^2 / R^2) = 0.2
    from cloudfit.modelling import iso_radius_fraction

    r_iso = 0.5 * iso_radius_fraction(0.1)
    dist = torch.linalg.vector_norm(kids_c - st.centres[0], dim=-1)
    # marching cubes on 64 voxels over the ball puts the surface within ~half a voxel (0.016 km)
    lo = r_iso - 0.125 * kids_r - 0.02
    hi = r_iso + 0.375 * kids_r + 0.02
    assert bool(((dist >= lo) & (dist <= hi)).all()), (dist - r_iso).tolist()
    field = metaball_density(kids_c, st.centres, st.radii, st.densities)
    assert float(field.min()) > 0.0  # none beyond the parent's support
    again, _ = detail_round(st, opts, 40, [], stage=2, seed=4)
    torch.testing.assert_close(again.centres, new.centres, rtol=0, atol=0)
    other, _ = detail_round(st, opts, 40, [], stage=2, seed=5)
    assert not torch.equal(other.centres, new.centres)


def test_detail_balls_defaults_by_target_kind():
    assert FitOptions().detail_balls_for("photo") == 48 and FitOptions().detail_balls_for("render") == 0
    assert FitOptions(detail_balls=0).detail_balls_for("photo") == 0
    assert FitOptions(detail_balls=5).detail_balls_for("render") == 5


def test_detail_round_off_adds_nothing():
    st = _state([[0.0, 0.0, 1.0]], [0.5], [2.0])
    new, added = detail_round(st, FitOptions(), 0, [], stage=0, seed=0)
    assert added == 0 and new is st


def test_fit_with_detail_keeps_the_better_pass_and_resumes(tmp_path):
    """``detail_balls``: after the full-size stage the children are grown and the stage runs once
    more; the result is the pass with the lower image loss (measured on this target: the pass with
    the children ends at a higher loss, so the plain fit's cloud is the result, bit for bit), and a
    fit killed inside the detail pass resumes to the same end."""
    target = tiny_target(3, n=6, size=32, res=24)
    plain = fit(target, quick(iters=[8, 8], max_balls=12), progress=False)
    opts = quick(iters=[8, 8], max_balls=12, detail_balls=6)
    ref = fit(target, opts, outdir=tmp_path / "ref", progress=False)
    rec = ref.info["final_structure_rounds"]
    assert rec["detail"] == dict(added=6, after_pass=0) and len(rec["passes"]) == 2
    assert all(p["cloud_rel_rmse"] > 0 for p in rec["passes"])
    assert rec["passes"][1]["balls"] == rec["passes"][0]["balls"] + 6
    best = int(np.argmin([p["image_loss"] for p in rec["passes"]]))
    assert rec["best"]["pass_index"] == best
    assert ref.iterations == plain.iterations + 8
    if best == 0:
        assert ref.num_balls == plain.num_balls
        torch.testing.assert_close(ref.state.centres, plain.state.centres, rtol=1e-9, atol=1e-12)
    else:
        assert ref.num_balls == plain.num_balls + 6
    assert_kill_resume_matches(target, opts, tmp_path / "run", ref, stop_after=20)  # inside the detail pass


def test_detail_children_only_where_a_view_sees_them():
    """``allowed`` drops children (twice as many are grown, the first allowed kept); ``seen_by_loss``
    allows a point only where it projects in front of a camera onto a pixel of loss weight > 0."""
    st = _state([[0.0, 0.0, 1.0]], [0.5], [2.0])
    opts = FitOptions(detail_balls=20)
    log: list = []
    new, added = detail_round(st, opts, 20, log, stage=2, seed=4, allowed=lambda p: (p[:, 2] >= 1.0).numpy())
    assert added == 20 and bool((new.centres[1:, 2] >= 1.0).all())
    assert log[-1]["grown"] == 40 and log[-1]["not_seen_by_the_loss"] > 0

    from cloudfit.fit.setup import build_model
    from cloudfit.fit.structure import _camera_float64, seen_by_loss

    target = tiny_target(3, n=6, size=32, res=24)
    model, _, _ = build_model(target, quick())
    cam = _camera_float64(model, target.width, target.height)
    fwd = cam.basis()[2]
    look, behind = cam.look_at, cam.position - fwd
    assert seen_by_loss([(model, target)])(torch.stack([look, behind])).tolist() == [True, False]
    px = cam.project(look[None])[0].numpy().astype(int)
    target.weight = target.weight.copy()
    target.weight[px[1], px[0]] = 0.0  # that pixel no longer in the loss
    assert seen_by_loss([(model, target)])(look[None]).tolist() == [False]


def test_prune_unseen_removes_only_unconstrained_balls():
    """At a fit's end a ball whose centre no weighted pixel sees is removed where the image loss does
    not need it (here: the loss ignores ball 1 entirely), kept where it does (ball 2 shades seen
    pixels from outside them), and seen balls are never tested."""
    from types import SimpleNamespace

    from cloudfit.fit.structure import prune_unseen

    st = _state([[-1.0, 0.0, 1.0], [1.0, 0.0, 1.0], [2.0, 0.0, 1.0]], [0.5, 0.5, 0.5], [1.0, 1.0, 1.0])

    def loss(s):
        x = s.centres[:, 0]
        needs_ball_2 = 0.0 if bool((x == 2.0).any()) else 10.0
        return 1.0 + float(s.densities[x < 0].sum()) + needs_ball_2

    def factory(s):
        return SimpleNamespace(params=SimpleNamespace(pack=lambda s_: s_), image_only_loss=loss)

    log: list = []
    out = prune_unseen(st, factory, lambda p: (p[:, 0] < 0).numpy(), FitOptions(), log, stage=2)
    assert out.centres[:, 0].tolist() == [-1.0, 2.0]
    assert log[-1]["action"] == "prune unseen" and log[-1]["tested"] == [1, 2] and log[-1]["balls"] == [1]
    same = prune_unseen(st, factory, lambda p: np.ones(p.shape[0], bool), FitOptions(), [], stage=2)
    assert same is st
