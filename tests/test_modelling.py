"""Fractal metaball clouds (paper section 4): determinism, flat bottoms, counts and bounds, the
marching-cubes surface, presets, the ``cloudfit model`` command and bad input."""

from __future__ import annotations

import math
import time
import tomllib

import numpy as np
import pytest
import torch

from cloudfit.gridio import GridWriteError, load_metaballs
from cloudfit.model_cli import model_command
from cloudfit.modelling import (
    CLOUD_TYPES,
    GrowthConfig,
    Metaballs,
    ModellingError,
    _level_counts,
    base_balls,
    grow,
    grow_cloud,
    grow_levels,
    iso_radius_fraction,
    isosurface,
)
from forward.metaballs import KERNEL_COEFFS, metaball_density


def _one_line_error(excinfo, *words):
    msg = str(excinfo.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, (w, msg)
    return msg


# ---------------------------------------------------------------- determinism


def test_same_seed_gives_same_balls():
    a = grow_cloud("cumulus", seed=5)
    b = grow_cloud("cumulus", seed=5)
    c = grow_cloud("cumulus", seed=6)
    assert a.equals(b)
    assert np.array_equal(a.centres, b.centres) and np.array_equal(a.radii, b.radii)
    assert not np.array_equal(a.centres[: len(c)], c.centres[: len(a)])
    # every level, too, and grow() from given base balls
    la, lb = grow_levels("towering_cumulus", seed=2, n_balls=120), grow_levels("towering_cumulus", seed=2, n_balls=120)
    assert all(x.equals(y) for x, y in zip(la, lb, strict=True))
    base = base_balls("cumulus", seed=1)
    assert grow(base, GrowthConfig(n_balls=60), seed=4)[-1].equals(grow(base, GrowthConfig(n_balls=60), seed=4)[-1])


def test_numpy_integer_seed_is_accepted():
    assert grow_cloud("cumulus", seed=np.int64(3), n_balls=40).equals(grow_cloud("cumulus", seed=3, n_balls=40))


# ---------------------------------------------------------------- flat bottoms


def test_fraction_below_base_falls_as_flat_bottom_rises():
    n_base = CLOUD_TYPES["cumulus"].n_base
    means = []
    for fb in (0.0, 0.5, 1.0):
        fr = []
        for seed in range(3):
            b = grow_cloud("cumulus", seed=seed, n_balls=200, flat_bottom=fb, upward_bias=0.0)
            fr.append(np.mean(b.centres[n_base:, 2] < 1.0))  # base_height = 1 km
        means.append(float(np.mean(fr)))
    # measured: 0.042, 0.003, 0.000
    assert means[0] > means[1] > means[2]
    assert means[0] > 0.02
    assert means[2] <= 0.005


def test_downward_triangles_get_no_weight_at_full_flat_bottom():
    from cloudfit.modelling import _triangle_weights

    normals = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 0.6, -0.8], [0, 0, -1.0]])
    cent = np.full((4, 3), 2.0)  # above the base
    w1 = _triangle_weights(normals, cent, GrowthConfig(flat_bottom=1.0, upward_bias=0.0, base_height=1.0))
    w0 = _triangle_weights(normals, cent, GrowthConfig(flat_bottom=0.0, upward_bias=0.0, base_height=1.0))
    np.testing.assert_allclose(w1, [1.0, 1.0, 0.0, 0.0])
    np.testing.assert_allclose(w0, [1.0, 1.0, 1.0, 1.0])
    up = _triangle_weights(normals, cent, GrowthConfig(flat_bottom=0.0, upward_bias=2.0))
    np.testing.assert_allclose(up, [3.0, 1.0, 1.0, 1.0])
    below = _triangle_weights(normals, cent - 5.0, GrowthConfig(flat_bottom=0.7, upward_bias=0.0, base_height=1.0))
    np.testing.assert_allclose(below[:2], [0.3, 0.3])


# ---------------------------------------------------------------- counts and bounds


@pytest.mark.parametrize("name,expected", [("cumulus", 338), ("towering_cumulus", 350), ("cumulonimbus", 358)])
def test_preset_ball_counts(name, expected):
    levels = grow_levels(name, seed=0)
    assert [len(x) for x in levels][0] == CLOUD_TYPES[name].n_base
    assert len(levels) == 4 and len(levels[-1]) == expected
    # new balls per level split 1 : 2 : 4 (level_growth 2), exactly
    new = np.diff([len(x) for x in levels]).tolist()
    assert new == _level_counts(expected - CLOUD_TYPES[name].n_base, 3, 2.0)
    # each level keeps the previous balls and adds smaller ones
    for prev, cur in zip(levels, levels[1:], strict=False):  # consecutive pairs: one shorter on purpose
        assert np.array_equal(cur.centres[: len(prev)], prev.centres)
        assert cur.radii[len(prev):].max() < prev.radii.max()


def test_configured_counts_and_levels():
    b = grow_levels("cumulus", seed=1, n_balls=120, levels=2)
    assert [len(x) for x in b] == [9, 9 + 37, 120]
    assert len(grow_cloud("cumulus", seed=1, n_balls=9, levels=0)) == 9
    assert _level_counts(10, 3, 1.0) == [4, 3, 3]
    assert sum(_level_counts(329, 3, 2.0)) == 329


def test_area_mode_without_target_count():
    cfg = GrowthConfig(levels=2, n_balls=None, children_per_km2=20.0)
    base = base_balls("cumulus", seed=0)
    few = grow(base, cfg, seed=0)[-1]
    many = grow(base, cfg.replace(children_per_km2=60.0), seed=0)[-1]
    assert len(base) < len(few) < len(many)
    assert grow(base, cfg, seed=0)[-1].equals(few)


def test_cloud_bounds_and_base_height():
    for name, (w_lo, w_hi), (h_lo, h_hi) in [("cumulus", (1.2, 2.6), (0.8, 1.6)),
                                            ("towering_cumulus", (2.0, 3.5), (2.4, 4.0)),
                                            ("cumulonimbus", (7.0, 12.0), (6.0, 9.5))]:
        balls = grow_cloud(name, seed=4)
        v = isosurface(balls, 0.1, 64)[0]  # the visible cloud: the iso-0.1 surface
        width = (v[:, :2].max(0) - v[:, :2].min(0)).max()
        height = v[:, 2].max() - v[:, 2].min()
        assert w_lo < width < w_hi, (name, width)
        assert h_lo < height < h_hi, (name, height)
        assert abs(v[:, 2].min() - 1.0) < 0.12, (name, v[:, 2].min())  # flat base at base_height = 1 km
    raised = grow_cloud("cumulus", seed=4, base_height=2.5)
    assert abs(isosurface(raised, 0.1, 64)[0][:, 2].min() - 2.5) < 0.12


def test_densities_and_radii_ranges():
    b = grow_cloud("cumulus", seed=2)
    assert 0.9 <= b.densities[:9].min() and b.densities.max() <= 1.1  # centre densities around 1
    assert b.radii.min() > 0.005 and b.radii.max() < 0.45  # km
    # radii shrink away from the centre: the outer half of level-3 balls is smaller than the inner half
    lv = grow_levels("cumulus", seed=2)
    new = lv[3]
    c3, r3 = new.centres[len(lv[2]):], new.radii[len(lv[2]):]
    d = np.linalg.norm(c3 - c3.mean(0), axis=1)
    assert r3[d > np.median(d)].mean() < r3[d <= np.median(d)].mean()


def test_growth_speed_350_balls():
    for name in CLOUD_TYPES:
        best = math.inf
        for seed in range(2):
            t0 = time.perf_counter()
            grow_cloud(name, seed=seed, n_balls=350)
            best = min(best, time.perf_counter() - t0)
        assert best < 2.0, (name, best)  # measured 0.06-0.3 s on the 2-core CPU


# ---------------------------------------------------------------- isosurface


def test_iso_radius_fraction_solves_the_kernel():
    for iso in (0.05, 0.1, 0.5, 0.9):
        q = iso_radius_fraction(iso) ** 2
        f = sum(a * q**k for k, a in enumerate(KERNEL_COEFFS))
        assert f == pytest.approx(iso, abs=1e-12)
    assert iso_radius_fraction(0.5) == pytest.approx(0.5)  # f(1/4) = 1/2


@pytest.mark.parametrize("iso", [0.1, 0.3])
def test_single_ball_surface_is_a_sphere_of_the_right_radius(iso):
    centre, radius = np.array([0.3, -0.2, 1.0]), 0.7
    ball = Metaballs(centre[None], [radius], [1.0])
    verts, faces, normals, areas, centroids = isosurface(ball, iso, 48)
    r_iso = radius * iso_radius_fraction(iso)
    assert areas.sum() == pytest.approx(4 * math.pi * r_iso**2, rel=0.02)  # measured within 0.3 %
    dist = np.linalg.norm(verts - centre, axis=1)
    assert np.abs(dist / r_iso - 1).max() < 0.01
    assert np.all(((centroids - centre) * normals).sum(1) > 0)  # outward normals
    # the vertices lie on the field's iso level
    field = metaball_density(torch.tensor(verts), torch.tensor(centre[None]), torch.tensor([radius]),
                             torch.tensor([1.0])).numpy()
    assert np.abs(field - iso).max() < 0.01


# ---------------------------------------------------------------- Metaballs and config


def test_metaballs_is_immutable_and_converts():
    b = Metaballs([[0, 0, 1.0]], [0.5], [1.0])
    with pytest.raises(ValueError):
        b.centres[0, 0] = 3.0
    c, r, d = b.to_torch(torch.float32)
    assert c.dtype == torch.float32 and c.shape == (1, 3) and r.shape == (1,) and d.shape == (1,)
    lo, hi = b.bounds()
    np.testing.assert_allclose(lo, [-0.5, -0.5, 0.5])
    np.testing.assert_allclose(hi, [0.5, 0.5, 1.5])
    grid = b.voxelize(32)
    assert max(grid.values.shape) == 32 and float(grid.values.max()) > 0.9


def test_config_from_dict_rejects_unknown_keys():
    cfg = GrowthConfig.from_dict({"levels": 2, "flat_bottom": 0.3})
    assert cfg.levels == 2 and cfg.flat_bottom == 0.3
    with pytest.raises(ModellingError) as e:
        GrowthConfig.from_dict({"levls": 2})
    _one_line_error(e, "levls", "did you mean 'levels'")
    with pytest.raises(ModellingError) as e:
        grow_cloud("cumulus", seed=0, flat_botom=0.5)
    _one_line_error(e, "flat_botom", "flat_bottom")


# ---------------------------------------------------------------- bad input


def test_negative_count_is_rejected():
    with pytest.raises(ValueError) as e:
        grow_cloud("cumulus", seed=0, n_balls=-5)
    _one_line_error(e, "n_balls", "expected", "-5", "pass")
    with pytest.raises(ValueError) as e:
        grow_cloud("cumulus", seed=0, n_balls=4)  # fewer than the 9 base balls
    _one_line_error(e, "n_balls", ">= 9", "4")
    with pytest.raises(ValueError) as e:
        grow_cloud("cumulus", seed=0, levels=-1)
    _one_line_error(e, "levels", "expected", "-1")


def test_zero_radius_is_rejected():
    with pytest.raises(ValueError) as e:
        Metaballs([[0, 0, 0], [1, 0, 0]], [0.5, 0.0], [1.0, 1.0])
    _one_line_error(e, "radii", "positive", "0.0", "ball 1")
    with pytest.raises(ValueError) as e:
        Metaballs([[0, 0, 0]], [0.5], [float("nan")])
    _one_line_error(e, "densities", "finite")


@pytest.mark.parametrize("seed", [1.5, "3", True, None])
def test_non_integer_seed_is_rejected(seed):
    with pytest.raises(ValueError) as e:
        grow_cloud("cumulus", seed=seed)
    _one_line_error(e, "seed", "expected an integer", repr(seed), "seed=3")


def test_bad_parameters_are_rejected():
    with pytest.raises(ValueError) as e:
        grow_cloud("cumulus", seed=0, flat_bottom=1.5)
    _one_line_error(e, "flat_bottom", "[0, 1]", "1.5")
    with pytest.raises(ValueError) as e:
        grow_cloud("cumulis", seed=0)
    _one_line_error(e, "cloud_type", "'cumulus'")
    with pytest.raises(ValueError) as e:
        grow_cloud("cumulus", seed=0, iso_level=5.0)
    _one_line_error(e, "iso_level", "field maximum")


# ---------------------------------------------------------------- cloudfit model


def test_model_command_writes_scene_and_metaballs(tmp_path):
    out = model_command("cumulus", 3, str(tmp_path / "cloud.toml"), n_balls=100, levels=2, flat_bottom=0.7)
    assert out == tmp_path / "cloud.toml"
    doc = tomllib.loads(out.read_text())
    assert set(doc) == {"density", "medium", "sun", "sky", "camera"}
    assert doc["density"] == {"metaballs_file": "cloud_metaballs.npz", "resolution": 96}
    assert doc["medium"] == {"extinction_scale": 40.0, "albedo": 0.99, "phase": "cornette_shanks", "g": 0.85,
                             "rayleigh_fraction": 0.05}
    assert doc["sun"] == {"elevation_deg": 45.0, "azimuth_deg": 30.0, "irradiance": [1.0, 1.0, 1.0]}
    assert doc["sky"] == {"model": "constant", "radiance": [0.05, 0.08, 0.15]}
    cam = doc["camera"]
    assert cam["up"] == [0.0, 0.0, 1.0] and cam["fov_deg"] == 40.0 and cam["width"] == cam["height"] == 128
    balls = load_metaballs(tmp_path / "cloud_metaballs.npz")
    assert balls.equals(grow_cloud("cumulus", seed=3, n_balls=100, levels=2, flat_bottom=0.7))
    lo, hi = balls.bounds()
    look, pos = np.array(cam["look_at"]), np.array(cam["position"])
    assert np.all(look > lo) and np.all(look < hi)
    assert pos[2] < look[2]  # slightly below
    # the whole support fits in the field of view
    assert np.linalg.norm(hi - lo) / 2 / np.linalg.norm(pos - look) < math.tan(math.radians(20))


def test_model_command_bad_output(tmp_path):
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    with pytest.raises(OSError) as e:
        model_command("cumulus", 0, str(blocker / "cloud.toml"))
    assert isinstance(e.value, GridWriteError)
    _one_line_error(e, str(blocker / "cloud.toml"), "choose")
    with pytest.raises(ValueError) as e:
        model_command("cumulus", 0, str(tmp_path / "cloud.npz"))
    _one_line_error(e, "output", ".toml")
    with pytest.raises(ValueError) as e:
        model_command("cumulus", 0.5, str(tmp_path / "cloud.toml"))
    _one_line_error(e, "seed")
    assert not list(tmp_path.glob("cloud*"))
