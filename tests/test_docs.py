"""The docs build and stay true: the tutorial's code runs and prints what it says, the mkdocs site
(API reference from the docstrings by mkdocstrings) builds with --strict, and every page is in the
nav."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def test_tutorial_runs_and_recovers_what_it_rendered(tmp_path):
    """Every ```python block of docs/tutorial.md, in order, in one fresh interpreter."""
    blocks = re.findall(r"```python\n(.*?)```", (DOCS / "tutorial.md").read_text(encoding="utf-8"), re.S)
    assert len(blocks) == 3
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", "\n".join(blocks)], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout
    assert "(24, 32, 3) float64" in out
    grad = float(re.search(r"d mean / d g = ([-+0-9.]+)", out).group(1))
    # the printed derivative is the true one: central difference of the same render in float64
    import torch

    import cloudfit

    scene = cloudfit.Scene.from_preset("cumulus").with_camera(width=32, height=24)

    def mean(g):
        out = cloudfit.render(scene, g=torch.tensor(g, dtype=torch.float64), dtype=torch.float64,
                              multiple_scattering="diffusion")
        return float(out.radiance.mean())

    fd = (mean(0.8 + 1e-4) - mean(0.8 - 1e-4)) / 2e-4
    assert abs(fd) > 1e-3 and grad == pytest.approx(fd, abs=6e-5)  # printed to 4 decimals
    g_fit, g_true = map(float, re.search(r"g = ([0-9.]+) \(truth ([0-9.]+)\)", out).groups())
    assert abs(g_fit - g_true) < 0.03, out
    rmse = float(re.search(r"cloud rel RMSE ([0-9.]+)%", out).group(1))
    assert rmse < 5.0, out


def _nav_pages(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    if isinstance(node, list):
        return [p for item in node for p in _nav_pages(item)]
    if isinstance(node, dict):
        return [p for v in node.values() for p in _nav_pages(v)]
    return []


def test_every_page_is_in_the_nav():
    yaml = pytest.importorskip("yaml")
    nav = yaml.safe_load((ROOT / "mkdocs.yml").read_text(encoding="utf-8"))["nav"]
    listed = set(_nav_pages(nav))
    pages = {str(p.relative_to(DOCS)) for p in DOCS.rglob("*.md")}
    assert pages - listed == set(), "add these pages to mkdocs.yml's nav"
    assert listed - pages == set(), "the nav lists pages that do not exist"


def test_site_builds_strict(tmp_path):
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings")
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(tmp_path / "site")],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    api = (tmp_path / "site" / "api" / "index.html").read_text(encoding="utf-8")
    # the reference really comes from the docstrings: a public function and its documented shapes
    assert "ordinates_source" in api and "(C, M, nx, ny, nz)" in api
