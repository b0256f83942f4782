"""The docs build and stay true: the mkdocs site (API reference from the docstrings by mkdocstrings)
builds with --strict, executing the tutorial notebook (docs/tutorial.md, mkdocs-jupyter) on the way;
what its cells printed on the built page is right; and every page is in the nav."""

from __future__ import annotations

import html
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
# what the tutorial's cells print, one <pre> per output of a cell, as nbconvert renders it
_OUTPUT = re.compile(r'<div class="[^"]*jp-OutputArea-output[^"]*" data-mime-type="([^"]+)"[^>]*>\s*<pre>(.*?)</pre>', re.S)


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The site, built once with --strict; that build also executes the tutorial notebook (a failing
    cell fails it). One torch thread, as on the project's CI machine."""
    for module in ("mkdocs", "mkdocstrings", "mkdocs_jupyter"):
        pytest.importorskip(module)
    out = tmp_path_factory.mktemp("site")
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1", OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def _tutorial_blocks() -> list[str]:
    """The notebook's code cells: jupytext's markdown form keeps them as ```python blocks."""
    return re.findall(r"```python\n(.*?)```", (DOCS / "tutorial.md").read_text(encoding="utf-8"), re.S)


def test_tutorial_notebook_is_executed_and_recovers_what_it_rendered(site):
    """The outputs on the built tutorial page: every cell printed, nothing on stderr (no warnings),
    and the numbers are right."""
    page = (site / "tutorial" / "index.html").read_text(encoding="utf-8")
    outputs = [(mime, html.unescape(re.sub(r"<[^>]+>", "", text))) for mime, text in _OUTPUT.findall(page)]
    assert [mime for mime, _ in outputs] == ["text/plain"] * len(_tutorial_blocks()) == ["text/plain"] * 3, outputs
    _check_tutorial_output("".join(text for _, text in outputs))
    # nbconvert, not mkdocs, renders the notebook's markdown: its links are site URLs; they must resolve
    for href in re.findall(r'href="([^"#:]+)(?:#[^"]*)?"', page):
        target = (site / "tutorial" / href).resolve()
        assert target.is_file() or (target / "index.html").is_file(), f"broken link {href!r} on the tutorial page"


def test_tutorial_code_runs_without_the_docs_tools(tmp_path):
    """Where mkdocs-jupyter is not installed, the same cells run as one script and print the same."""
    try:
        import mkdocs_jupyter  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("covered by test_tutorial_notebook_is_executed_and_recovers_what_it_rendered")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", "\n".join(_tutorial_blocks())], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    _check_tutorial_output(proc.stdout)


def _check_tutorial_output(out: str) -> None:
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


def test_api_reference_sees_what_the_lazy_dataset_package_exports():
    """cloudfit.dataset imports its names on first use (a module __getattr__ over ``_LAZY``);
    mkdocstrings (and type checkers) read its ``if TYPE_CHECKING:`` imports instead. Both, and
    ``__all__``, must list the same names from the same modules, and each name must resolve."""
    import ast
    import importlib

    import cloudfit.dataset as D

    tree = ast.parse((ROOT / "cloudfit" / "dataset" / "__init__.py").read_text(encoding="utf-8"))
    block = next(node for node in tree.body if isinstance(node, ast.If) and ast.unparse(node.test) == "TYPE_CHECKING")
    static = {alias.asname or alias.name: node.module for node in block.body if isinstance(node, ast.ImportFrom)
              for alias in node.names}
    assert static == D._LAZY
    assert sorted(D.__all__) == sorted(name for name in D._LAZY if not name.startswith("_"))
    for name, module in D._LAZY.items():
        assert getattr(D, name) is getattr(importlib.import_module(module), name), name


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


def test_site_builds_strict(site):
    api = (site / "api" / "index.html").read_text(encoding="utf-8")
    # the reference really comes from the docstrings: a public function and its documented shapes
    assert "ordinates_source" in api and "(C, M, nx, ny, nz)" in api
    # ... also for a lazy package (cloudfit.dataset: its names are imported on first use)
    assert 'id="cloudfit.dataset.generate"' in api and 'id="cloudfit.dataset.verify"' in api
