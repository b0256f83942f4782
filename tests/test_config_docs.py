"""The docs' key tables are the ones the schema generates (``python -m cloudfit.config_docs``): they
cannot drift from what the validator checks (they had: ground_albedo was documented as rgb)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from cloudfit import config_docs


def test_generated_tables_are_current():
    stale = [path.name for path, (old, new) in config_docs.generated().items() if old != new]
    assert not stale, f"regenerate the key tables of {stale}: python -m cloudfit.config_docs"


def test_tables_say_what_the_schema_checks():
    scene = config_docs.scene_tables()
    assert "| `ground_albedo` | float | `0.1` |  | [0, 1] |" in scene
    assert "| `tolerance` | float | `0.05` |  | (0, 1) | multiple_scattering = auto: the per-pixel relative error" in scene
    assert "| `metaballs[i].radius` | float | required | km | (0, 1e6] |" in scene
    assert "| `position` | vec3 | required | km | each [-1e6, 1e6] |" in scene
    assert "### [medium] (required)" in scene and "### [render]\n" in scene
    fit = config_docs.options_table()
    assert "| `solver` | str | `\"adam\"` |  | one of `adam`, `lbfgs`" in fit
    assert "\\|luminance error\\|" in fit  # a '|' in a description does not break the table
    data = config_docs.dataset_tables()
    assert "| `g` | drawn float | `[0.75, 0.9]` |  | (-1, 1) |" in data


def test_fill_keeps_the_prose_around_the_markers():
    text = "intro\n<!-- BEGIN generated: x -->\nold\n<!-- END generated -->\noutro\n"
    assert config_docs.fill(text, "x", "new\n") == "intro\n<!-- BEGIN generated: x -->\nnew\n<!-- END generated -->\noutro\n"
    with pytest.raises(ValueError, match="BEGIN generated: y"):
        config_docs.fill(text, "y", "new")


def test_check_command():
    proc = subprocess.run([sys.executable, "-m", "cloudfit.config_docs", "--check"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
