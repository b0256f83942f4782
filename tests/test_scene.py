"""Scene files: the preset round-trips, bad input gives one clear line, CLI render writes EXR+PNG."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from cloudfit.errors import CloudfitInputError
from cloudfit.imageio import read_exr
from cloudfit.presets import preset
from cloudfit.scene import build_scene, load_scene, parse_scene

GOOD = """
[density]
metaballs = [ { centre = [0.0, 0.0, 1.0], radius = 0.5, density = 1.0 },
              { centre = [0.3, 0.0, 1.1], radius = 0.3, density = 0.8 } ]
resolution = 24
[medium]
extinction_scale = 20.0
[sun]
elevation_deg = 40.0
azimuth_deg = -60.0
[camera]
position = [0.0, -4.0, 1.0]
look_at = [0.0, 0.0, 1.0]
width = 16
height = 12
"""


def write(tmp_path, text, name="scene.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_good_scene_builds(tmp_path):
    cfg = load_scene(write(tmp_path, GOOD))
    st = build_scene(cfg, device="cpu")
    assert st.density.values.shape == st.density.spec.shape
    assert st.camera.width == 16 and st.camera.height == 12
    assert abs(float(st.sun.direction.norm()) - 1) < 1e-6 and float(st.sun.direction[2]) > 0


@pytest.mark.parametrize(
    "change, key",
    [
        (("[medium]\nextinction_scale = 20.0\n", "[medium]\n"), "medium.extinction_scale"),  # missing key
        (("extinction_scale = 20.0", 'extinction_scale = "big"'), "medium.extinction_scale"),  # wrong type
        (("radius = 0.5", "radius = -0.5"), "density.metaballs[0].radius"),  # negative radius
        (("elevation_deg = 40.0", "elevation_deg = nan"), "sun.elevation_deg"),  # NaN
        (("width = 16", "width = 16\ncolour = 3"), "camera.colour"),  # unknown key
    ],
)
def test_bad_scene_names_file_and_key(tmp_path, change, key):
    p = write(tmp_path, GOOD.replace(*change))
    with pytest.raises(CloudfitInputError) as err:
        load_scene(p)
    msg = str(err.value)
    assert key in msg and str(p) in msg and "\n" not in msg


def _grid_scene(tmp_path, grid_name):
    return write(tmp_path, GOOD.replace(
        "metaballs = [ { centre = [0.0, 0.0, 1.0], radius = 0.5, density = 1.0 },\n"
        "              { centre = [0.3, 0.0, 1.1], radius = 0.3, density = 0.8 } ]",
        f'grid_file = "{grid_name}"\ngrid_lower = [-1.0, -1.0, 0.0]\ngrid_upper = [1.0, 1.0, 2.0]'))


def test_grid_scene_renders_and_bad_grids_fail(tmp_path):
    np.save(tmp_path / "ok.npy", np.ones((8, 8, 8), np.float32))
    st = build_scene(load_scene(_grid_scene(tmp_path, "ok.npy")), device="cpu")
    assert st.density.values.shape == (8, 8, 8)
    (tmp_path / "broken.npy").write_bytes(b"not a numpy file")
    np.save(tmp_path / "flat.npy", np.ones((8, 8), np.float32))
    for name in ("broken.npy", "flat.npy", "missing.npy"):
        with pytest.raises(CloudfitInputError) as err:
            build_scene(load_scene(_grid_scene(tmp_path, name)), device="cpu")
        assert name in str(err.value) and "\n" not in str(err.value)


def test_cli_bad_scene_is_one_line_exit_2(tmp_path):
    p = write(tmp_path, GOOD.replace("radius = 0.5", "radius = -0.5"))
    proc = subprocess.run([sys.executable, "-m", "cloudfit.cli", "render", str(p), "-o", str(tmp_path / "x.exr")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    err_lines = [l for l in proc.stderr.splitlines() if l.startswith("cloudfit: error")]
    assert len(err_lines) == 1 and "density.metaballs[0].radius" in err_lines[0]
    assert "Traceback" not in proc.stderr


def test_cli_render_writes_exr_png_with_alpha_and_aovs(tmp_path):
    p = write(tmp_path, GOOD)
    out = tmp_path / "img.exr"
    proc = subprocess.run([sys.executable, "-m", "cloudfit.cli", "render", str(p), "-o", str(out)], capture_output=True,
                          text=True)
    assert proc.returncode == 0, proc.stderr
    data = read_exr(out)
    assert data["RGB"].shape == (12, 16, 3) and data["A"].shape == (12, 16)
    assert (data["A"] >= 0).all() and (data["A"] <= 1).all() and data["A"].max() > 0.5
    assert "depth" in data and "sun_single" in data
    assert out.with_suffix(".png").is_file()
    assert "render:" in proc.stderr  # stage timings are printed


def test_preset_is_valid_and_sun_is_above_horizon():
    cfg = parse_scene(preset("cumulus"))
    st = build_scene(cfg, device="cpu")
    assert st.metaballs[0].shape[0] >= 20
    assert float(st.sun.direction[2]) > 0


def test_scene_format_doc_lists_every_key():
    from pathlib import Path

    from cloudfit.scene import SECTIONS

    doc = (Path(__file__).parent.parent / "docs" / "scene-format.md").read_text()
    for name, cls in SECTIONS.items():
        assert f"### [{name}]" in doc
        for key in cls.model_fields:
            assert f"| `{key}` |" in doc, f"docs/scene-format.md lacks {name}.{key}"


def test_scene_format_doc_tables_are_the_generated_ones():
    """Every row (type, default, unit, limits, meaning) is what the schema says: the tables are
    generated by ``python -m cloudfit.config_docs`` (they had drifted: ground_albedo)."""
    from pathlib import Path

    from cloudfit.config_docs import scene_tables

    doc = (Path(__file__).parent.parent / "docs" / "scene-format.md").read_text()
    assert scene_tables().strip() in doc, "regenerate docs/scene-format.md's tables: python -m cloudfit.config_docs"
    assert "| `ground_albedo` | float |" in doc
