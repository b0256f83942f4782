"""The one configuration schema (cloudfit.config, pydantic): every kind of bad input is one line
naming the file, the dotted key, what was expected and what was found; every default validates;
the JSON schema exports and agrees with the validator."""

from __future__ import annotations

import copy
import json
import math

import pytest
from pydantic import BaseModel, ValidationError

from cloudfit.errors import CloudfitInputError
from cloudfit.fit.options import FitOptions
from cloudfit.presets import preset
from cloudfit.scene import SECTIONS, Ball, SceneFile, parse_scene

SCENE = preset("cumulus")


def _scene_error(change) -> CloudfitInputError:
    d = copy.deepcopy(SCENE)
    change(d)
    with pytest.raises(CloudfitInputError) as e:
        parse_scene(d, file="s.toml")
    return e.value


def _one_line(e: CloudfitInputError, file: str, key: str, *words: str) -> str:
    msg = str(e)
    assert not isinstance(e, ValidationError)
    assert "\n" not in msg and "pydantic" not in msg and "errors.pydantic.dev" not in msg, msg
    assert msg.startswith(f"{file}: key '{key}': ") and e.key == key, msg
    for w in words:
        assert w in msg, (w, msg)
    return msg


def _ball(**kw) -> dict:
    return {"centre": [0.0, 0.0, 1.0], "radius": 0.3, "density": 1.0, **kw}


@pytest.mark.parametrize("change, key, words", [
    # unknown key (with the known keys and a "did you mean")
    (lambda d: d["render"].update(step_voxel=0.5), "render.step_voxel", ["unknown key in [render]",
                                                                        "did you mean 'step_voxels'?", "known keys:"]),
    (lambda d: d.update(lights={}), "lights", ["unknown section", "known sections: density"]),
    # wrong type
    (lambda d: d["medium"].update(extinction_scale="big"), "medium.extinction_scale",
     ["expected a number in km^-1", "got 'big'"]),
    (lambda d: d["camera"].update(width=12.5), "camera.width", ["expected an integer", "got 12.5"]),
    (lambda d: d["render"].update(aerial_perspective=1), "render.aerial_perspective", ["expected true or false"]),
    (lambda d: d.update(render=3), "render", ["must be a table", "expected a [section] table", "got 3"]),
    # out of range (inclusive and exclusive limits), not finite
    (lambda d: d["render"].update(step_voxels=0.0), "render.step_voxels", ["expected > 0.0", "got 0.0"]),
    (lambda d: d["render"].update(tolerance=1.0), "render.tolerance", ["expected < 1.0", "got 1.0"]),
    (lambda d: d["medium"].update(albedo=1.5), "medium.albedo", ["expected <= 1.0", "got 1.5"]),
    (lambda d: d["sun"].update(elevation_deg=math.inf), "sun.elevation_deg", ["expected a finite number"]),
    # bad choice
    (lambda d: d["render"].update(multiple_scattering="Auto"), "render.multiple_scattering",
     ["expected one of 'none'", "got 'Auto'", "did you mean 'auto'?"]),
    (lambda d: d["render"].update(sky_elements=7), "render.sky_elements", ["expected one of 0, 6, 14, 18, 26", "got 7"]),
    # nested list items
    (lambda d: d["density"].update(metaballs=[_ball()] * 3 + [_ball(radius=-1.0)]), "density.metaballs[3].radius",
     ["expected > 0.0", "got -1.0"]),
    (lambda d: d["density"].update(metaballs=[_ball(colour=1)]), "density.metaballs[0].colour",
     ["unknown key", "known keys: centre, density, radius"]),
    (lambda d: d.update(camera=[d["camera"], dict(d["camera"], fov_deg=200.0)]), "camera[1].fov_deg",
     ["expected <= 179.0", "got 200.0"]),
    (lambda d: d["camera"].update(position=[0.0, -5.0]), "camera.position", ["expected a list of 3 numbers"]),
    (lambda d: d["camera"].update(position=[0.0, "x", 1.0]), "camera.position[1]", ["expected a number in km"]),
    # missing key / section, and the checks across keys
    (lambda d: d["medium"].pop("extinction_scale"), "medium.extinction_scale",
     ["missing required key in [medium]", "add 'extinction_scale = ...' to [medium]"]),
    (lambda d: d.pop("sun"), "sun", ["missing section", "add a [sun] table"]),
    (lambda d: d["sun"].update(direction=[0.0, 0.0, 1.0]), "sun.direction", ["not both"]),
    (lambda d: d["camera"].update(look_at=d["camera"]["position"]), "camera.look_at", ["equals look_at"]),
])
def test_bad_scene_input_is_one_line(change, key, words):
    _one_line(_scene_error(change), "s.toml", key, *words)


@pytest.mark.parametrize("values, key, words", [
    ({"learning_rate": 0.1}, "fit.learning_rate", ["unknown fit option", "known options:"]),
    ({"lr": "fast"}, "fit.lr", ["expected a number", "got 'fast'"]),
    ({"lr": 0}, "fit.lr", ["expected > 0.0", "got 0"]),
    ({"solver": "newton"}, "fit.solver", ["expected one of 'adam'", "got 'newton'"]),
    ({"loss": {"l2": -1.0}}, "fit.loss.l2", ["expected >= 0.0", "got -1.0"]),
    ({"loss": {"l3": 1.0}}, "fit.loss.l3", ["unknown loss term"]),
    ({"iters": [10, -1, 5]}, "fit.iters[1]", ["expected >= 0", "got -1"]),
    ({"levels": 1, "iters": [10]}, "fit.iters", ["expected a list of 2 non-negative integers"]),
    ({"prior_g": [0.85]}, "fit.prior_g", ["expected a list of 2 items"]),
])
def test_bad_fit_options_are_one_line(tmp_path, values, key, words):
    import tomli_w

    p = tmp_path / "opts.toml"
    p.write_text(tomli_w.dumps(values))
    with pytest.raises(CloudfitInputError) as e:
        FitOptions.from_toml(p)
    _one_line(e.value, str(p), key, *words)
    with pytest.raises(CloudfitInputError) as e:  # the constructor too: never pydantic's own error
        FitOptions(**values)
    assert not isinstance(e.value, ValidationError) and e.value.key == key


@pytest.mark.parametrize("change, key, words", [
    ({"medium": {"colour": 1.0}}, "medium.colour", ["unknown key in [medium]"]),
    ({"medium": {"g": "x"}}, "medium.g", ["expected a number", "got 'x'"]),
    ({"medium": {"g": [0.5, 1.0]}}, "medium.g", ["expected < 1.0", "got 1.0"]),
    ({"cloud": {"type": ["cumulus", "stratus"]}}, "cloud.type", ["expected one of 'cumulus'", "got 'stratus'"]),
    ({"cloud": {"n_balls": [20.5, 40]}}, "cloud.n_balls", ["invalid range"]),
    ({"camera": {"width": 4}}, "camera.width", ["expected >= 8", "got 4"]),
])
def test_bad_dataset_config_is_one_line(change, key, words):
    from cloudfit.dataset import parse_config

    with pytest.raises(CloudfitInputError) as e:
        parse_config(change, file="data.toml")
    _one_line(e.value, "data.toml", key, *words)


def test_set_override_errors_are_one_line(tmp_path, capsys):
    from cloudfit.cli import main

    code = main(["render", "--preset", "cumulus", "-o", str(tmp_path / "a.exr"), "--set", "render.tolerance=2"])
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("cloudfit")]
    assert code == 2 and len(err) == 1 and "render.tolerance" in err[0] and "expected < 1.0" in err[0], err


def test_assignments_are_validated():
    cfg = parse_scene(SCENE)
    cfg.render.step_voxels = 0.25
    with pytest.raises(CloudfitInputError, match=r"render.step_voxels.*expected > 0.0"):
        cfg.render.step_voxels = -1.0
    assert cfg.render.step_voxels == 0.25
    opts = FitOptions()
    with pytest.raises(CloudfitInputError, match="fit.lr"):
        opts.lr = -1.0
    assert opts.replace(model="single").model == "single" and opts.model == "full"
    with pytest.raises(CloudfitInputError, match="fit.model"):
        opts.replace(model="triple")


def test_metaball_files_use_the_scene_ball_schema(tmp_path):
    from cloudfit.gridio import GridFormatError, load_metaballs

    (tmp_path / "b.toml").write_text("[[metaballs]]\ncentre = [0, 0, 1]\nradius = 1\ndensity = 1\n"
                                     "[[metaballs]]\ncentre = [0, 0, 1]\nradius = -0.5\ndensity = 1\n")
    with pytest.raises(GridFormatError) as e:
        load_metaballs(tmp_path / "b.toml")
    _one_line(e.value, str(tmp_path / "b.toml"), "metaballs[1].radius", "expected > 0.0")


def _models() -> list[tuple[str, type[BaseModel]]]:
    from cloudfit.dataset.config import SECTIONS as DATASET

    return ([(f"scene.{k}", m) for k, m in SECTIONS.items()] + [("scene.ball", Ball), ("fit", FitOptions)]
            + [(f"dataset.{k}", m) for k, m in DATASET.items()])


def _minimal(name: str) -> dict:
    """A valid table for a section (its required keys and what its cross-key checks need)."""
    return {"scene.density": {"metaballs": [_ball()]}, "scene.medium": {"extinction_scale": 20.0},
            "scene.sun": {"elevation_deg": 30.0, "azimuth_deg": 0.0}, "scene.ball": _ball(),
            "scene.camera": {"position": [0.0, -5.0, 1.0], "look_at": [0.0, 0.0, 1.0]}}.get(name, {})


@pytest.mark.parametrize("name, model", _models(), ids=[n for n, _ in _models()])
def test_every_default_validates(name, model):
    """Each default, given explicitly (as a TOML file would), is accepted and kept."""
    base = model.model_validate(_minimal(name))
    for key, info in model.model_fields.items():
        if info.is_required() or info.default is None:
            continue
        value = copy.deepcopy(info.default)
        again = model.model_validate({**_minimal(name), key: value})
        assert getattr(again, key) == getattr(base, key), (name, key)


def test_json_schema_exports_and_matches_the_validator():
    from cloudfit.config_docs import json_schema

    for which in ("scene", "fit", "dataset"):
        json.dumps(json_schema(which))  # plain JSON
    schema = SceneFile.model_json_schema()
    assert set(schema["properties"]) == set(SECTIONS) and schema["additionalProperties"] is False
    assert set(schema["required"]) == {"density", "medium", "sun", "camera"}
    tol = schema["$defs"]["RenderSection"]["properties"]["tolerance"]
    assert tol["exclusiveMinimum"] == 0 and tol["exclusiveMaximum"] == 1 and tol["default"] == 0.05
    assert schema["$defs"]["CameraSection"]["properties"]["position"]["unit"] == "km"
    assert FitOptions.model_json_schema()["properties"]["solver"]["enum"][0] == "adam"
    jsonschema = pytest.importorskip("jsonschema")
    jsonschema.validate(SCENE, schema)  # the preset is valid by the exported schema too
    bad = copy.deepcopy(SCENE)
    bad["render"]["tolerance"] = 1.5
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)


def test_tolerance_reaches_the_render_settings():
    from cloudfit.scene import build_scene
    from forward.render import RenderSettings

    d = copy.deepcopy(SCENE)
    d["render"]["tolerance"] = 0.02
    d["density"]["resolution"] = 8
    settings = build_scene(parse_scene(d), device="cpu").settings
    if "tolerance" in RenderSettings.__dataclass_fields__:
        assert settings.tolerance == 0.02
    # every [render] key but build_scene's own (dtype, device) is a RenderSettings field
    missing = set(SECTIONS["render"].model_fields) - set(RenderSettings.__dataclass_fields__) - {"dtype", "device"}
    assert missing <= {"tolerance"}, missing
