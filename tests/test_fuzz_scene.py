"""Property-based fuzzing (hypothesis) of the scene parser, ``cloudfit render`` and its ``--set`` path:
any TOML document either renders (a tiny image, every pixel finite) or exits 2 with one line on
stderr, never a traceback. Derandomised with a bounded number of examples, so CI is repeatable."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
import tomli_w  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from cloudfit.cli import main  # noqa: E402
from cloudfit.scene import SECTIONS  # noqa: E402

BASE = {
    "density": {"metaballs": [{"centre": [0.0, 0.0, 1.5], "radius": 0.4, "density": 1.0},
                              {"centre": [0.3, 0.0, 1.6], "radius": 0.25, "density": 0.8}], "resolution": 12},
    "medium": {"extinction_scale": 20.0, "albedo": 0.99, "g": 0.8, "phase": "cornette_shanks"},
    "sun": {"elevation_deg": 40.0, "azimuth_deg": 120.0, "irradiance": [1.0, 1.0, 1.0]},
    "sky": {"model": "constant", "radiance": [0.05, 0.08, 0.15]},
    "camera": {"position": [0.0, -5.0, 1.3], "look_at": [0.0, 0.0, 1.5], "fov_deg": 30.0, "width": 12, "height": 10},
    "render": {"step_voxels": 0.5},
}
SIZE_KEYS = {"width", "height", "resolution", "sky_view_grid", "pattern_size", "max_order", "ordinates_n"}

numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64), st.integers(-10**12, 10**12),
                    st.sampled_from([0, -1, 1e-300, 1e300, 1e39, -0.0]))
scalars = st.one_of(numbers, st.booleans(), st.text(max_size=8), st.sampled_from(
    ["none", "diffusion", "discrete_ordinates", "auto", "Auto", "henyey_greenstein", "atmosphere", "cpu", "float64"]))
values = st.one_of(scalars, st.lists(numbers, max_size=4), st.lists(scalars, max_size=3),
                   st.dictionaries(st.text(max_size=5), scalars, max_size=2))
small_sizes = st.one_of(st.integers(-3, 24), st.sampled_from([0, 10**9, 2.5, "8"]))


def _keys_of(section: str) -> list[str]:
    return list(SECTIONS[section].model_fields) + ["not_a_key"]


@st.composite
def mutated_scenes(draw):
    doc = copy.deepcopy(BASE)
    for _ in range(draw(st.integers(1, 4))):
        section = draw(st.sampled_from(sorted(SECTIONS) + ["unknown_section"]))
        action = draw(st.sampled_from(["set", "set", "perturb", "perturb", "perturb", "method", "delete",
                                       "replace_section"]))
        if action == "replace_section":
            doc[section] = draw(values)
            continue
        if section not in doc or not isinstance(doc[section], dict):
            doc[section] = {}
        keys = _keys_of(section) if section in SECTIONS else ["x"]
        key = draw(st.sampled_from(keys))
        if action == "method":  # a valid choice of a render option: renders must stay finite
            from forward.render import MULTIPLE_SCATTERING_METHODS

            doc["render"] = dict(doc.get("render") if isinstance(doc.get("render"), dict) else {})
            doc["render"]["multiple_scattering"] = draw(st.sampled_from(list(MULTIPLE_SCATTERING_METHODS)))
            doc["render"]["sky_elements"] = draw(st.sampled_from([0, 6]))
            continue
        if action == "perturb":  # a value near a valid one: scaled, maybe negative
            old = BASE.get(section, {}).get(key) if isinstance(BASE.get(section), dict) else None
            f = draw(st.floats(-2.0, 4.0))
            if isinstance(old, (int, float)) and not isinstance(old, bool):
                doc[section][key] = type(old)(old * f) if isinstance(old, float) else max(int(old * f), -1)
            elif isinstance(old, list) and all(isinstance(x, (int, float)) for x in old):
                doc[section][key] = [float(x) * f for x in old]
            continue
        if action == "delete":
            doc[section].pop(key, None)
        else:
            doc[section][key] = draw(small_sizes if key in SIZE_KEYS else values)
    return doc


def _check_outcome(code: int, err: str, out_exr) -> None:
    assert "Traceback" not in err, err
    if code == 0:
        from cloudfit.imageio import read_exr

        rgb = read_exr(out_exr)["RGB"]
        assert np.isfinite(rgb).all()
    else:
        lines = [line for line in err.strip().splitlines() if line.startswith("cloudfit")]
        assert code == 2 and len(lines) == 1 and lines[0].startswith("cloudfit: error:"), (code, err)


def _toml(doc) -> str | None:
    try:
        return tomli_w.dumps(doc)
    except (TypeError, ValueError):  # not representable in TOML (e.g. a mixed array): nothing to test
        return None


FUZZ = settings(max_examples=40, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@FUZZ
@given(doc=mutated_scenes())
def test_any_scene_renders_or_is_one_line(doc, tmp_path_factory, capsys):
    text = _toml(doc)
    if text is None:
        return
    d = tmp_path_factory.mktemp("fuzz")
    (d / "s.toml").write_text(text)
    capsys.readouterr()
    code = main(["render", str(d / "s.toml"), "-o", str(d / "o.exr")])
    _check_outcome(code, capsys.readouterr().err, d / "o.exr")


@FUZZ
@given(section=st.sampled_from(sorted(SECTIONS) + ["nosuch"]), key=st.text(
    alphabet=st.sampled_from("abcdefghijklmnopqrstuvwxyz_"), min_size=1, max_size=14) | st.sampled_from(
    sorted({k for s in SECTIONS for k in _keys_of(s)})), value=st.one_of(
    st.text(max_size=12), numbers.map(lambda v: repr(v) if not (isinstance(v, float) and math.isnan(v)) else "nan"),
    st.sampled_from(["[1, 2, 3]", "[1e39, 0, 0]", "true", "'x'", "{a = 1}", "[]", "1e6", "-5", "inf", "7"])))
def test_any_set_override_renders_or_is_one_line(section, key, value, tmp_path_factory, capsys):
    d = tmp_path_factory.mktemp("fuzzset")
    (d / "s.toml").write_text(tomli_w.dumps(BASE))
    if key in SIZE_KEYS and value.lstrip("-").isdigit() and 64 < int(value) < 10**6:
        value = "64"  # a valid but large image or grid is slow, not wrong: keep the examples tiny
    capsys.readouterr()
    code = main(["render", str(d / "s.toml"), "-o", str(d / "o.exr"), "--set", f"{section}.{key}={value}"])
    _check_outcome(code, capsys.readouterr().err, d / "o.exr")
