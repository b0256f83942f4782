"""cloudfit fit --batch: one report per target and a summary, finished targets skipped on a rerun,
bad targets reported in their row (the others still fitted), bad sources refused in one line."""

from __future__ import annotations

import csv
import json

import pytest
import tomli_w
import torch

from cloudfit.cli import main
from cloudfit.fit.batch import list_targets
from cloudfit.fit.targets import random_cloud_scene


@pytest.fixture(scope="module", autouse=True)
def _threads():
    torch.set_num_threads(1)


def _make(folder, name, seed):
    scene = random_cloud_scene(seed, n_balls=2, size=20, resolution=14)
    (folder / f"{name}.toml").write_text(tomli_w.dumps(scene))
    assert main(["render", str(folder / f"{name}.toml"), "-o", str(folder / f"{name}.exr")]) == 0


def test_batch_fits_every_target_and_resumes(tmp_path, capsys):
    src = tmp_path / "targets"
    src.mkdir()
    _make(src, "a", 1)
    _make(src, "b", 2)
    (src / "c.exr").write_bytes((src / "a.exr").read_bytes())  # a render without its scene: its row says so
    out = tmp_path / "out"
    args = ["fit", "--batch", str(src), "-o", str(out), "--iters", "3,3", "--quiet", "--set", "model=scene",
            "--set", "uncertainty=false"]
    rc = main(args)
    assert rc == 3  # one target failed
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert [r["name"] for r in rows] == ["a", "b", "c"]
    assert rows[0]["status"] != "error" and rows[1]["status"] != "error"  # fitted (6 iterations: maybe poor_fit)
    assert rows[2]["status"] == "error" and "--scene" in rows[2]["error"]
    for n in ("a", "b"):
        rep = json.loads((out / n / "report.json").read_text())
        assert rep["iterations"] == 6 and not (out / n / "checkpoint.pt").exists()
    mtime = (out / "a" / "report.json").stat().st_mtime_ns
    (src / "c.exr").unlink()
    assert main(args) in (0, 3)  # a and b are done: nothing is refitted
    assert (out / "a" / "report.json").stat().st_mtime_ns == mtime
    assert len(json.loads((out / "summary.json").read_text())) == 2


def test_batch_sources_are_checked(tmp_path, capsys):
    lst = tmp_path / "list.txt"
    lst.write_text("# targets\nmissing.exr\n")
    assert main(["fit", "--batch", str(lst), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "target not found" in err and "list.txt:2" in err and "Traceback" not in err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["fit", "--batch", str(empty), "-o", str(tmp_path / "o")]) == 2
    assert "no targets" in capsys.readouterr().err
    (empty / "x.png").write_bytes(b"")
    (empty / "x.mask.png").write_bytes(b"")
    assert [t["name"] for t in list_targets(empty)] == ["x"] and list_targets(empty)[0]["mask"].endswith("x.mask.png")


def test_batch_on_a_local_ray_cluster_matches_the_in_process_batch(tmp_path):
    """--ray local: the fits run as Ray tasks (the checkout shipped as the runtime_env) and give the
    same fitted scenes, byte for byte, as the in-process batch (one torch thread each)."""
    pytest.importorskip("ray")
    import ray

    from cloudfit.fit import FitOptions
    from cloudfit.fit.batch import run_batch

    src = tmp_path / "targets"
    src.mkdir()
    _make(src, "a", 1)
    _make(src, "b", 2)
    opts = FitOptions(iters=[3, 3], levels=1, model="scene", uncertainty=False, poor_fit_rmse=0)
    local = run_batch(src, tmp_path / "local", opts)
    try:
        remote = run_batch(src, tmp_path / "ray", opts, ray_address="local")
    finally:
        ray.shutdown()
    assert [r["status"] for r in remote] == [r["status"] for r in local] and all(not r["error"] for r in remote)
    for n in ("a", "b"):
        assert (tmp_path / "ray" / n / "fitted_scene.toml").read_bytes() == \
            (tmp_path / "local" / n / "fitted_scene.toml").read_bytes()
