"""Reliability of the command line and the Python API (issue 13): one line and exit 2 for bad input,
never a traceback; outputs never overwritten by the wrong format; settings validated at render."""

import dataclasses

import pytest
import torch

from cloudfit.cli import main


def _run(capsys, *argv):
    code = main(list(argv))
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    return code, [line for line in cap.err.strip().splitlines() if line.startswith("cloudfit")], cap


def test_non_utf8_scene_and_options_are_one_line(tmp_path, capsys):
    bad = tmp_path / "grid.npy"
    bad.write_bytes(b"\x93NUMPY\x01\x00\xff\xfe binary")
    code, err, _ = _run(capsys, "render", str(bad), "-o", str(tmp_path / "a.exr"))
    assert code == 2 and len(err) == 1 and "UTF-8" in err[0] and str(bad) in err[0]
    from cloudfit.errors import CloudfitInputError
    from cloudfit.fit.options import FitOptions

    with pytest.raises(CloudfitInputError, match="UTF-8"):
        FitOptions.from_toml(bad)


def test_sky_elements_outside_the_supported_set_is_refused(tmp_path, capsys):
    code, err, _ = _run(capsys, "render", "--preset", "cumulus", "-o", str(tmp_path / "a.exr"),
                        "--set", "render.sky_elements=7")
    assert code == 2 and len(err) == 1 and "sky_elements" in err[0] and "26" in err[0]


def test_sky_refuses_non_exr_output_and_non_finite_angles(tmp_path, capsys):
    png = tmp_path / "s.png"
    code, err, _ = _run(capsys, "sky", "--sun-elevation", "10", "-o", str(png))
    assert code == 2 and ".exr" in err[0] and not png.exists()
    for flag, value in (("--sun-azimuth", "inf"), ("--altitude", "nan"), ("--altitude", "-5")):
        code, err, _ = _run(capsys, "sky", "--sun-elevation", "10", flag, value, "-o", str(tmp_path / "s.exr"))
        assert code == 2 and len(err) == 1 and flag in err[0], (flag, value, err)


def test_no_command_exits_2_and_version(capsys):
    assert main([]) == 2
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert "cloudfit" in capsys.readouterr().out


def test_render_settings_are_validated_at_render():
    from cloudfit.presets import preset
    from cloudfit.scene import build_scene, parse_scene
    from forward.render import render

    sc = build_scene(parse_scene(preset("cumulus")))
    settings = dataclasses.replace(sc.settings)
    settings.multiple_scattering = "Auto"  # a typo after construction
    with pytest.raises(ValueError, match="multiple_scattering"):
        render(sc.density, sc.medium, sc.sun, sc.sky, sc.camera, settings)
    settings = dataclasses.replace(sc.settings)
    settings.step_voxels = -1
    with pytest.raises(ValueError, match="step_voxels"):
        render(sc.density, sc.medium, sc.sun, sc.sky, sc.camera, settings)
    assert torch.isfinite(render(sc.density, sc.medium, sc.sun, sc.sky, sc.camera, sc.settings).radiance).all()
