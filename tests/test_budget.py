"""Requests that would exhaust memory are refused before allocating, with one line naming the
estimate, the limit and the setting that lowers the request (forward.budget)."""

import numpy as np
import pytest
from PIL import Image

from cloudfit.cli import main
from cloudfit.presets import preset
from cloudfit.scene import build_scene, parse_scene
from forward.budget import MemoryBudgetError, check_memory, memory_limit_bytes


def test_limit_from_environment(monkeypatch):
    monkeypatch.setenv("CLOUDFIT_MAX_MEMORY_GB", "2")
    assert memory_limit_bytes() == 2 * 1024**3
    check_memory(1.9 * 1024**3, "x", "y")
    with pytest.raises(MemoryBudgetError, match=r"needs about 2\.1 GiB, above the memory limit of 2\.0 GiB; lower it"):
        check_memory(2.1 * 1024**3, "x", "lower it")
    monkeypatch.setenv("CLOUDFIT_MAX_MEMORY_GB", "lots")
    with pytest.raises(MemoryBudgetError, match="number of GiB"):
        memory_limit_bytes()


def _run(capsys, *argv):
    code = main(list(argv))
    text = capsys.readouterr().err
    assert "Traceback" not in text
    return code, [line for line in text.strip().splitlines() if line.startswith("cloudfit: error")]


@pytest.mark.parametrize("override, setting", [("render.step_voxels=1e-6", "render.step_voxels"),
                                               ("density.resolution=1024", "density.resolution")])
def test_cli_refuses_huge_render(tmp_path, capsys, override, setting):
    code, err = _run(capsys, "render", "--preset", "cumulus", "-o", str(tmp_path / "a.exr"), "--set", override)
    assert code == 2
    assert len(err) == 1 and "GiB" in err[0] and setting in err[0] and "CLOUDFIT_MAX_MEMORY_GB" in err[0], err
    assert not (tmp_path / "a.exr").exists()


def test_cli_refuses_huge_sky(tmp_path, capsys):
    code, err = _run(capsys, "sky", "--sun-elevation", "10", "--width", "16384", "--height", "8192",
                     "-o", str(tmp_path / "s.exr"))
    assert code == 2 and len(err) == 1 and "--width" in err[0]


def test_render_api_refuses_before_allocating():
    from forward.render import RenderSettings, render

    cfg = parse_scene(preset("cumulus"))
    sc = build_scene(cfg)
    with pytest.raises(MemoryBudgetError, match="ray march"):
        render(sc.density, sc.medium, sc.sun, sc.sky, sc.camera, RenderSettings(step_voxels=1e-6))


def test_large_jpeg_is_decoded_reduced(tmp_path, monkeypatch):
    from cloudfit.fit.targets import load_target

    rng = np.random.default_rng(0)
    img = np.empty((2000, 3000, 3), np.uint8)
    img[:] = (60, 90, 160)  # a blue sky (a grey frame has no sky for the mask: refused)
    img[500:1500, 800:2200] = 230  # a bright "cloud"
    img = np.clip(img.astype(int) + rng.integers(-5, 6, img.shape), 0, 255).astype(np.uint8)
    path = tmp_path / "big.jpg"
    Image.fromarray(img).save(path, quality=90)
    # a full decode (3000 x 2000 x 3 float64, three copies) is ~0.4 GiB; the reduced one ~0.03 GiB
    monkeypatch.setenv("CLOUDFIT_MAX_MEMORY_GB", "0.1")
    target = load_target(path, max_size=128)
    assert max(target.image.shape[:2]) <= 128
    # the reduced decode keeps the picture: the bright block is where it was
    lum = target.image.mean(-1)
    H, W = lum.shape
    assert lum[H // 2, W // 2] > 2 * lum[2, 2]
    from cloudfit.imageio import read_image_linear

    with pytest.raises(MemoryBudgetError, match="decoding a 3000x2000 image"):
        read_image_linear(path)
