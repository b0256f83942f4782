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


def test_sun_given_twice_is_refused_and_set_replaces_the_other_form(tmp_path, capsys):
    from cloudfit.errors import CloudfitInputError
    from cloudfit.presets import preset
    from cloudfit.scene import parse_scene

    d = preset("cumulus")
    d["sun"]["direction"] = [0.0, 0.0, 1.0]
    with pytest.raises(CloudfitInputError, match="not both"):
        parse_scene(d)
    code, err, _ = _run(capsys, "render", "--preset", "cumulus", "-o", str(tmp_path / "a.exr"),
                        "--set", "sun.direction=[0.0, 0.3, 1.0]", "--set", "camera.width=16", "--set", "camera.height=16")
    assert code == 0, err


def test_negative_grid_density_is_refused(tmp_path):
    import numpy as np

    from cloudfit.errors import CloudfitInputError
    from cloudfit.presets import preset
    from cloudfit.scene import build_scene, parse_scene

    v = np.zeros((8, 8, 8), np.float32)
    v[3:5, 3:5, 3:5] = 1.0
    v[4, 4, 4] = -0.5
    np.savez(tmp_path / "g.npz", density=v, lower=np.array([-1.0, -1.0, 0.0]), upper=np.array([1.0, 1.0, 2.0]))
    d = preset("cumulus")
    d["density"] = {"grid_file": "g.npz"}
    with pytest.raises(CloudfitInputError, match=r"negative density.*\(4, 4, 4\)"):
        build_scene(parse_scene(d, file=str(tmp_path / "s.toml"), base_dir=tmp_path))


def test_text_file_as_npy_gets_no_pickle_advice(tmp_path):
    from cloudfit.gridio import GridFormatError, load_density_grid

    p = tmp_path / "g.npy"
    p.write_text("not an array\n")
    with pytest.raises(GridFormatError) as exc:
        load_density_grid(p, (0, 0, 0), (1, 1, 1))
    assert "allow_pickle" not in str(exc.value)


def test_outputs_follow_the_umask(tmp_path):
    import os

    from cloudfit.imageio import write_exr

    old = os.umask(0o022)
    try:
        path = write_exr(tmp_path / "x.exr", __import__("numpy").zeros((2, 2, 3), "float32"))
    finally:
        os.umask(old)
    assert (os.stat(path).st_mode & 0o777) == 0o644


def test_mask_of_another_shape_is_refused(tmp_path):
    import numpy as np
    from PIL import Image

    from cloudfit.errors import CloudfitInputError
    from cloudfit.fit.targets import read_mask_file

    Image.fromarray(np.zeros((10, 30), np.uint8)).save(tmp_path / "m.png")
    with pytest.raises(CloudfitInputError, match="another shape"):
        read_mask_file(tmp_path / "m.png", (20, 20))
    Image.fromarray(np.full((40, 40), 255, np.uint8)).save(tmp_path / "m2.png")  # same aspect: resampled
    cloud, ignore = read_mask_file(tmp_path / "m2.png", (20, 20))
    assert cloud.shape == (20, 20) and cloud.all()


@pytest.mark.parametrize("override, key", [("output.exposure=1e6", "output.exposure"),
                                           ("sky.radiance=[1e39, 0.0, 0.0]", "sky.radiance")])
def test_values_that_overflow_are_refused_before_rendering(tmp_path, capsys, override, key):
    out = tmp_path / "a.exr"
    code, err, _ = _run(capsys, "render", "--preset", "cumulus", "-o", str(out), "--set", override)
    assert code == 2 and len(err) == 1 and key.split(".")[1] in err[0], err
    assert not out.exists()


def test_exr_target_without_its_scene_is_refused(tmp_path, capsys):
    """An EXR (a render) without --scene was silently fitted as a photo with a default camera."""
    import numpy as np

    from cloudfit.imageio import write_exr

    img = np.empty((16, 16, 3), np.float32)
    img[:] = (0.02, 0.04, 0.1)  # blue sky
    img[4:12, 4:12] = 0.5
    write_exr(tmp_path / "t.exr", img)
    code, err, _ = _run(capsys, "fit", str(tmp_path / "t.exr"), "-o", str(tmp_path / "o"), "--quiet")
    assert code == 2 and len(err) == 1 and "--scene" in err[0] and "--kind photo" in err[0], err
    from cloudfit.fit import load_target

    assert load_target(tmp_path / "t.exr", kind="photo").kind == "photo"  # explicitly asked for: allowed


def test_blank_and_skyless_photos_get_one_line(tmp_path, capsys):
    """An all-black photo ran 200 s to 'RMSE 4e29 %', an all-white one was fitted with exit 0; a
    frame with no sky (all 'cloud') cannot give the fit its background: each is one line, exit 2."""
    import numpy as np
    from PIL import Image

    for name, value in (("black", 0), ("white", 255)):
        Image.fromarray(np.full((40, 50, 3), value, np.uint8)).save(tmp_path / f"{name}.png")
        code, err, _ = _run(capsys, "fit", str(tmp_path / f"{name}.png"), "-o", str(tmp_path / name), "--quiet")
        assert code == 2 and len(err) == 1 and "blank" in err[0], err
    rng = np.random.default_rng(0)
    grey = (200 + 40 * rng.random((40, 50, 1))).repeat(3, 2).astype(np.uint8)  # bright, grey, no blue anywhere
    Image.fromarray(grey).save(tmp_path / "grey.png")
    code, err, _ = _run(capsys, "fit", str(tmp_path / "grey.png"), "-o", str(tmp_path / "g"), "--quiet")
    assert code == 2 and len(err) == 1 and "no sky" in err[0] and "--mask" in err[0], err


def test_a_second_fit_into_the_same_folder_leaves_no_stale_outputs(tmp_path, capsys):
    """A fit ending early (no cloud) into the folder of an earlier fit left that fit's scene and
    images beside the new report."""
    import json

    import numpy as np
    import tomli_w

    from cloudfit.fit.targets import random_cloud_scene
    from cloudfit.imageio import write_exr

    sd = random_cloud_scene(3, n_balls=3, size=16, resolution=16)
    (tmp_path / "s.toml").write_text(tomli_w.dumps(sd))
    assert main(["render", str(tmp_path / "s.toml"), "-o", str(tmp_path / "t.exr")]) == 0
    out = tmp_path / "fit"
    code, _, _ = _run(capsys, "fit", str(tmp_path / "t.exr"), "--scene", str(tmp_path / "s.toml"), "-o", str(out),
                      "--quiet", "--iters", "2,2", "--set", "model=single", "--set", "poor_fit_rmse=0")
    assert code == 0 and (out / "fitted_scene.toml").is_file() and (out / "fit.exr").is_file()
    write_exr(tmp_path / "empty.exr", np.zeros((16, 16, 3), np.float32), np.zeros((16, 16), np.float32))
    code, _, _ = _run(capsys, "fit", str(tmp_path / "empty.exr"), "--scene", str(tmp_path / "s.toml"), "-o", str(out),
                      "--quiet")
    rep = json.loads((out / "report.json").read_text())
    assert rep["status"] == "no_cloud"
    left = sorted(p.name for p in out.iterdir())
    assert "fitted_scene.toml" not in left and "fit.exr" not in left and "side_by_side.png" not in left, left


def test_unwritable_outputs_are_refused_before_any_work(tmp_path, capsys):
    """'-o /proc/out.exr' failed after rendering and named a temp file; '-o FILE/x.exr' raised
    '[Errno 17] File exists' after the work; 'generate --rerender -1' was accepted."""
    (tmp_path / "afile").write_text("x")
    for target in ("/proc/out.exr", str(tmp_path / "afile" / "sub" / "out.exr")):
        code, err, _ = _run(capsys, "render", "--preset", "cumulus", "-o", target)
        assert code == 2 and len(err) == 1 and target in err[0] and "cannot write" in err[0], err
    code, err, _ = _run(capsys, "fit", "-o", str(tmp_path / "afile" / "fit"), "--quiet")
    assert code == 2 and len(err) == 1 and "is a file, not a directory" in err[0], err
    code, err, _ = _run(capsys, "generate", "-o", str(tmp_path / "ds"), "--verify", "--rerender", "-1")
    assert code == 2 and len(err) == 1 and "--rerender" in err[0], err
    code, err, _ = _run(capsys, "generate", "-o", str(tmp_path / "afile" / "ds"), "-n", "1")
    assert code == 2 and len(err) == 1 and "not a directory" in err[0], err


def test_generate_takes_set_like_render_and_fit(tmp_path, capsys):
    """One ``--set section.key=value`` syntax for render, fit and generate (generate had none)."""
    import tomllib

    assert main(["generate", "--print-config", "--set", "medium.g=0.8", "--set", "dataset.num_samples=3"]) == 0
    printed = tomllib.loads(capsys.readouterr().out)
    assert printed["medium"]["g"] == 0.8 and printed["dataset"]["num_samples"] == 3
    for bad, words in ((["--set", "medium.gg=0.8"], "'medium.gg': unknown key"),
                       (["--set", "medium.g=2"], "'medium.g': invalid value"),
                       (["--set", "medium"], "expected section.key=value")):
        assert main(["generate", "-o", str(tmp_path / "ds"), *bad]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and words in err, err
    assert not (tmp_path / "ds" / "samples").exists()


def test_library_logs_instead_of_printing(tmp_path, capsys, caplog):
    """From Python nothing is printed: messages go to the ``cloudfit`` loggers (the CLI shows them)."""
    import logging

    from cloudfit import dataset as D

    cfg = D.load_config(None, sets=["dataset.num_samples=1", "camera.width=24", "camera.height=16"])
    caplog.set_level(logging.INFO, logger="cloudfit")
    D.generate(cfg, tmp_path / "ds", workers=1, progress=True)
    out = capsys.readouterr()
    assert out.out == "" and out.err == ""
    assert any("samples present" in m for m in caplog.messages)
