"""Synthetic training data (``cloudfit generate``, issue 7): config validation before rendering,
per-sample determinism, bit-exact re-rendering, atomic commits, resume after SIGKILL and after
crashes at every step of a commit, verify, the local pool vs in-process vs Ray giving the same bytes,
and the PyTorch Dataset.

Runs that start processes use a snapshot of the package sources (other people edit the checkout
while tests run, and the dataset records a hash of the rendering code)."""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch

from cloudfit import dataset as D
from cloudfit.errors import CloudfitInputError

ROOT = Path(__file__).resolve().parent.parent

# tiny scenes: ~0.05-0.1 s per sample on one core
SMALL = {
    "dataset": {"seed": 7, "num_samples": 10},
    "cloud": {"type": ["cumulus", "towering_cumulus"], "n_balls": [16, 40], "levels": 1, "mc_resolution": 20,
              "resolution": 20},
    "medium": {"extinction_scale": {"log_uniform": [20.0, 60.0]}, "albedo": [0.95, 1.0], "g": [0.7, 0.9]},
    "sun": {"elevation_deg": [20.0, 60.0], "azimuth_deg": [0.0, 360.0]},
    "sky": {"brightness": [0.5, 1.5]},
    "camera": {"width": 24, "height": 20, "fill": [0.7, 0.9]},
    "render": {"multiple_scattering": {"choice": ["none", "diffusion"], "weights": [1, 2]}},
    "output": {"fsync": False},
}


def small(**changes) -> dict:
    d = json.loads(json.dumps(SMALL))
    for dotted, v in changes.items():
        sec, key = dotted.split("__", 1)
        d.setdefault(sec, {})[key] = v
    return d


def write_config(path: Path, data: dict) -> Path:
    import tomli_w

    path.write_text(tomli_w.dumps(data))
    return path


def tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def group_alive(pgid: int) -> list[int]:
    """Live (not zombie) processes of a process group."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[2]) == pgid and fields[0] != "Z":
            pids.append(int(d.name))
    return pids


@pytest.fixture(scope="module")
def snapshot(tmp_path_factory) -> Path:
    """A frozen copy of cloudfit/ and forward/ for subprocess runs."""
    dst = tmp_path_factory.mktemp("code")
    for pkg in ("cloudfit", "forward"):
        shutil.copytree(ROOT / pkg, dst / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def cli_env(snapshot: Path, **extra) -> dict:
    env = dict(os.environ, PYTHONPATH=str(snapshot), OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    env.update(extra)
    return env


# ``cloudfit generate`` with a crash injected: installs cloudfit.dataset.store's fault hook (None in
# production), which ends the process with os._exit(99) at the n-th pass through a commit point.
# argv: "<point>:<n>", then the generate arguments.
CRASH_MAIN = """
import os, sys
from cloudfit.cli import main
from cloudfit.dataset import store
point, _, n = sys.argv[1].partition(":")
passes = [0]
def hook(name):
    if name == point:
        passes[0] += 1
        if passes[0] >= int(n or 1):
            os._exit(99)
store._fault_hook = hook
sys.exit(main(["generate", *sys.argv[2:]]))
"""


def run_cli(snapshot: Path, args: list[str], cwd: Path, timeout: float = 120, crash_at: str | None = None,
            **env) -> subprocess.CompletedProcess:
    entry = ["-m", "cloudfit.cli", "generate"] if crash_at is None else ["-c", CRASH_MAIN, crash_at]
    return subprocess.run([sys.executable, *entry, *args], cwd=cwd, env=cli_env(snapshot, **env),
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, snapshot) -> tuple[Path, Path]:
    """(config path, dataset) of an uninterrupted in-process run (one process, --workers 1)."""
    d = tmp_path_factory.mktemp("ref")
    cfg = write_config(d / "data.toml", SMALL)
    r = run_cli(snapshot, ["--config", str(cfg), "-o", str(d / "ds"), "--workers", "1", "--quiet"], cwd=d)
    assert r.returncode == 0, r.stderr
    return cfg, d / "ds"


# --------------------------------------------------------------------------------------------------
# config
# --------------------------------------------------------------------------------------------------


def test_default_config_is_valid_and_documented():
    cfg = D.load_config(None)
    assert cfg.dataset.num_samples == 16 and cfg.camera.width == 64
    assert D.parse_config(cfg.to_dict()).to_dict() == cfg.to_dict()  # round trip
    md = D.config_markdown()
    for name, cls in D.SECTIONS.items():
        for key in cls.model_fields:
            assert f"`{key}`" in md, (name, key)
    doc = (ROOT / "docs" / "dataset.md")
    if doc.exists():
        text = doc.read_text()
        for name, cls in D.SECTIONS.items():
            for key in cls.model_fields:
                assert f"`{key}`" in text, f"docs/dataset.md misses [{name}] {key}"


def test_distributions_forms():
    cfg = D.parse_config(small(medium__g=0.8, cloud__type="cumulus", sun__elevation_deg={"uniform": [30, 40]},
                               sky__brightness={"choice": [0.5, 2.0], "weights": [0, 1]}, cloud__n_balls=[20, 22]))
    assert cfg.medium.g == D.Dist("fixed", (0.8,))
    assert cfg.cloud.type.kind == "fixed"
    draws = [D.draw_parameters(cfg, 1, i) for i in range(40)]
    assert all(d["medium.g"] == 0.8 for d in draws)
    assert all(30 <= d["sun.elevation_deg"] <= 40 for d in draws)
    assert all(d["sky.brightness"] == 2.0 for d in draws)  # weight 0 never drawn
    assert {d["cloud.n_balls"] for d in draws} == {20, 21, 22}  # integer range, inclusive
    ext = [d["medium.extinction_scale"] for d in draws]
    assert min(ext) >= 20 and max(ext) <= 60


@pytest.mark.parametrize("change, key", [
    ({"medium__colour": 1.0}, "medium.colour"),                       # unknown key
    ({"camera__widht": 64}, "camera.widht"),
    ({"medium__g": [0.9, 0.7]}, "medium.g"),                          # lo > hi
    ({"medium__g": [0.5, 1.0]}, "medium.g"),                          # g must stay < 1
    ({"medium__albedo": 1.2}, "medium.albedo"),
    ({"medium__extinction_scale": {"log_uniform": [0.0, 10.0]}}, "medium.extinction_scale"),
    ({"medium__extinction_scale": {"uniform": [1, 2], "weights": [1]}}, "medium.extinction_scale"),
    ({"medium__extinction_scale": {"normal": [1, 2]}}, "medium.extinction_scale"),
    ({"cloud__type": ["cumulus", "stratus"]}, "cloud.type"),
    ({"cloud__type": "cumulonimbus", "cloud__n_balls": [20, 60]}, "cloud.n_balls"),  # < 44 base balls
    ({"cloud__n_balls": [20.5, 40]}, "cloud.n_balls"),
    ({"sky__brightness": {"choice": [1.0, 2.0], "weights": [0, 0]}}, "sky.brightness"),
    ({"render__multiple_scattering": "monte_carlo"}, "render.multiple_scattering"),
    ({"camera__fov_deg": 120.0, "camera__fill": 1.5}, "camera.fill"),
    ({"dataset__num_samples": 0}, "dataset.num_samples"),
])
def test_bad_config_names_the_key(change, key):
    with pytest.raises(CloudfitInputError) as e:
        D.parse_config(small(**change), file="data.toml")
    msg = str(e.value)
    assert key in msg and "data.toml" in msg and "\n" not in msg


def test_unknown_section():
    with pytest.raises(CloudfitInputError, match="unknown section"):
        D.parse_config({**SMALL, "lights": {}})


def _no_render(monkeypatch):
    def boom(*a, **k):  # pragma: no cover - must not be reached
        raise AssertionError("rendering started")

    monkeypatch.setattr(D.runners, "render_sample_files", boom)  # what the in-process runner calls


def test_bad_config_or_output_fails_before_rendering(tmp_path, monkeypatch, capsys):
    from cloudfit.cli import main

    _no_render(monkeypatch)
    bad = write_config(tmp_path / "bad.toml", small(medium__g=[0.9, 0.1]))
    assert main(["generate", "--config", str(bad), "-o", str(tmp_path / "ds")]) == 2
    err = capsys.readouterr().err
    assert "medium.g" in err and "impossible range" in err and not (tmp_path / "ds").exists()

    unknown = write_config(tmp_path / "unknown.toml", small(sun__zenith_deg=3.0))
    assert main(["generate", "--config", str(unknown), "-o", str(tmp_path / "ds")]) == 2
    assert "sun.zenith_deg" in capsys.readouterr().err

    # unwritable output: below a regular file (works as root too, where permissions do not bite)
    (tmp_path / "afile").write_text("x")
    good = write_config(tmp_path / "good.toml", SMALL)
    assert main(["generate", "--config", str(good), "-o", str(tmp_path / "afile" / "ds")]) == 2
    assert "cannot write the dataset" in capsys.readouterr().err
    assert main(["generate", "--config", str(good), "-o", str(tmp_path / "afile")]) == 2
    assert "not a directory" in capsys.readouterr().err

    # an existing dataset made with another config is refused, before rendering
    cfg = D.parse_config(SMALL)
    D.prepare_output(tmp_path / "old", cfg)
    other = write_config(tmp_path / "other.toml", small(medium__albedo=0.9))
    assert main(["generate", "--config", str(other), "-o", str(tmp_path / "old")]) == 2
    assert "different config" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------
# determinism
# --------------------------------------------------------------------------------------------------


def test_parameters_depend_only_on_seed_and_index():
    a = D.parse_config(small(dataset__num_samples=10))
    b = D.parse_config(small(dataset__num_samples=100000, medium__g=[0.1, 0.2]))
    for i in (0, 3, 9):
        pa, pb = D.draw_parameters(a, 7, i), D.draw_parameters(b, 7, i)
        assert pa == D.draw_parameters(a, 7, i)
        # another g distribution changes g only
        assert {k: v for k, v in pa.items() if k != "medium.g"} == {k: v for k, v in pb.items() if k != "medium.g"}
        assert pa["medium.g"] != pb["medium.g"]
    assert D.draw_parameters(a, 7, 0) != D.draw_parameters(a, 7, 1)
    assert D.draw_parameters(a, 7, 0) != D.draw_parameters(a, 8, 0)


def test_render_sample_is_bit_exact_and_scene_toml_reproduces_it():
    from cloudfit.imageio import read_exr
    from cloudfit.scene import build_scene, parse_scene
    from forward.render import render

    cfg = D.parse_config(small(render__multiple_scattering="diffusion"))
    s1 = D.render_sample_files(cfg, 7, 4)
    prev = torch.get_num_threads()
    torch.set_num_threads(2)  # the caller's thread count does not matter: samples render on 1 thread
    try:
        s2 = D.render_sample_files(cfg.to_dict(), 7, 4)
    finally:
        torch.set_num_threads(prev)
    assert set(s1.files) == set(D.SAMPLE_FILES)
    assert s1.files == s2.files
    labels = json.loads(s1.files["labels.json"])
    assert labels["seed"] == [7, 4] and labels["id"] == "0000004"
    for k in ("cloud_type", "cloud_n_balls", "medium_g", "medium_albedo", "medium_extinction_scale", "sun_elevation_deg",
              "sun_azimuth_deg", "camera_azimuth_deg", "camera_elevation_deg", "sky_model", "sky_brightness", "coverage"):
        assert k in labels
    scene = tomllib.loads(s1.files["scene.toml"].decode())
    assert scene["medium"]["g"] == labels["medium_g"]
    assert len(scene["density"]["metaballs"]) == labels["cloud_n_balls_actual"] == labels["cloud_n_balls"]

    # the written scene renders to exactly the stored image
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"cf-test-{os.getpid()}.exr"
    tmp.write_bytes(s1.files["image.exr"])
    try:
        exr = read_exr(tmp)
    finally:
        tmp.unlink()
    assert exr["RGB"].shape == (20, 24, 3)
    for layer in ("A", "depth", "mask", "sun_single", "sun_diffusion", "background"):
        assert layer in exr, layer
    assert set(np.unique(exr["mask"])) <= {0.0, 1.0}
    np.testing.assert_array_equal(exr["mask"] > 0, exr["A"] > cfg.output.mask_alpha)
    st = build_scene(parse_scene(scene))
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            res = render(st.density, st.medium, st.sun, st.sky, st.camera, st.settings, st.ray_hull())
    finally:
        torch.set_num_threads(prev)
    np.testing.assert_array_equal(res.radiance.float().numpy(), exr["RGB"])


# --------------------------------------------------------------------------------------------------
# generate, resume, verify (in process)
# --------------------------------------------------------------------------------------------------


def test_generate_verify_and_detect_damage(tmp_path, reference):
    _, ref = reference
    cfg = D.parse_config(SMALL)
    out = tmp_path / "ds"
    rep = D.generate(cfg, out, workers=1, progress=False)
    assert rep.rendered == 10 and rep.already_done == 0
    assert tree_hashes(out) == tree_hashes(ref)  # in-process here == CLI run in a fresh process
    rows = D.read_manifest(out)
    assert [r["index"] for r in rows] == list(range(10))
    assert rows[3]["seed"] == [7, 3] and rows[3]["path"] == "samples/0000003"
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["config"] == cfg.to_dict() and meta["code_version"]["source_sha256"]
    pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    table = pq.read_table(out / "manifest.parquet")
    assert table.column("index").to_pylist() == list(range(10))
    assert table.column("medium_g").to_pylist() == [r["labels"]["medium_g"] for r in rows]

    # rerun: nothing to do, nothing changes
    before = tree_hashes(out)
    assert D.generate(cfg, out, workers=1, progress=False).rendered == 0
    assert tree_hashes(out) == before

    ok = D.verify(out, rerender=2, rerender_seed=0)
    assert ok.ok, ok.problems
    assert len(ok.rerendered) == 2 and ok.samples == 10 and ok.files == 50

    # damage: a flipped byte, a missing file, an extra sample directory
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    p = bad / "samples" / "0000002" / "image.exr"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 1
    p.write_bytes(bytes(data))
    (bad / "samples" / "0000005" / "mask.png").unlink()
    shutil.copytree(bad / "samples" / "0000001", bad / "samples" / "0000010")
    rep = D.verify(bad)
    text = "\n".join(rep.problems)
    assert not rep.ok
    assert "0000002/image.exr: SHA-256 differs" in text and "0000005/mask.png: missing" in text
    assert "0000010" in text


def test_resume_extends_and_repairs(tmp_path, reference, caplog):
    _, ref = reference
    out = tmp_path / "ds"
    D.generate(D.parse_config(small(dataset__num_samples=4)), out, workers=1, progress=False)
    # a broken sample (as a bug or a disk error could leave) and a stale temporary directory
    (out / "samples" / "0000001" / "image.png").write_bytes(b"truncated")
    (out / ".tmp" / "0000003-1-abcd").mkdir(parents=True)
    (out / ".tmp" / "0000003-1-abcd" / "image.exr").write_bytes(b"half")
    caplog.set_level(logging.INFO, logger="cloudfit")
    rep = D.generate(D.parse_config(SMALL), out, workers=1, progress=False)
    logs = caplog.messages
    assert rep.already_done == 3 and rep.rendered == 7
    assert any("broken" in s for s in logs) and any("unfinished" in s for s in logs)
    assert tree_hashes(out) == tree_hashes(ref)  # same as one uninterrupted run of 10
    with pytest.raises(CloudfitInputError, match="more samples"):
        D.generate(D.parse_config(small(dataset__num_samples=5)), out, workers=1, progress=False)


def test_rerun_repairs_a_same_size_corruption_and_keeps_what_is_not_ours(tmp_path, reference, caplog):
    """A corrupted sample file of the right size was kept by a rerun (only --verify found it); a
    directory with a sample's name that cloudfit did not write was silently deleted."""
    import json as _json

    _, ref = reference
    out = tmp_path / "ds"
    D.generate(D.parse_config(SMALL), out, workers=1, progress=False)
    victim = out / "samples" / "0000002" / "image.png"
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte, same size
    victim.write_bytes(bytes(data))
    foreign = out / "samples" / "0000004"
    import shutil as _sh

    _sh.rmtree(foreign)
    foreign.mkdir()
    (foreign / "notes.txt").write_text("my own file")
    (out / "samples" / "README").write_text("also mine")
    caplog.set_level(logging.INFO, logger="cloudfit")
    rep = D.generate(D.parse_config(SMALL), out, workers=1, progress=False)
    logs = caplog.messages
    assert rep.rendered == 2, logs
    assert any("0000002 is broken" in s and "SHA-256" in s for s in logs), logs
    moved = list((out / "unrecognised").iterdir())
    assert len(moved) == 1 and (moved[0] / "notes.txt").read_text() == "my own file"
    assert (out / "samples" / "README").read_text() == "also mine" and any("README" in s for s in logs)
    ours = {k: v for k, v in tree_hashes(out).items() if k.startswith("samples/0")}
    assert ours == {k: v for k, v in tree_hashes(ref).items() if k.startswith("samples/")}
    assert _json.loads((out / "samples" / "0000002" / "sample.json").read_text())["id"] == "0000002"


def test_second_concurrent_run_is_refused(tmp_path):
    out = tmp_path / "ds"
    cfg = D.parse_config(small(dataset__num_samples=1))
    D.prepare_output(out, cfg)
    fd = os.open(out, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        with pytest.raises(CloudfitInputError, match="another cloudfit generate"):
            D.generate(cfg, out, workers=1, progress=False)
    finally:
        os.close(fd)


def test_commit_is_atomic_and_idempotent(tmp_path):
    cfg = D.parse_config(small(render__multiple_scattering="none"))
    s = D.render_sample_files(cfg, 7, 0)
    final = D.commit_sample(tmp_path, s, fsync=False)
    assert final == tmp_path / "samples" / "0000000"
    assert sorted(p.name for p in final.iterdir()) == sorted([*D.SAMPLE_FILES, "sample.json"])
    rec = json.loads((final / "sample.json").read_text())
    for name, info in rec["files"].items():
        assert hashlib.sha256((final / name).read_bytes()).hexdigest() == info["sha256"]
    before = tree_hashes(final)
    D.commit_sample(tmp_path, s, fsync=False)  # already there: kept, the copy dropped
    assert tree_hashes(final) == before and not any((tmp_path / ".tmp").iterdir())


# --------------------------------------------------------------------------------------------------
# processes: SIGKILL, crash points, pool, Ray
# --------------------------------------------------------------------------------------------------


def test_sigkill_then_resume_gives_the_uninterrupted_dataset(tmp_path, snapshot, reference):
    """Start ``cloudfit generate`` with 2 worker processes, SIGKILL it once the first samples are
    committed, rerun: every file equals the uninterrupted single-process run's, byte for byte."""
    cfg, ref = reference
    out = tmp_path / "ds"
    args = ["--config", str(cfg), "-o", str(out), "--workers", "2", "--quiet"]
    proc = subprocess.Popen([sys.executable, "-m", "cloudfit.cli", "generate", *args], cwd=tmp_path,
                            env=cli_env(snapshot), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 90
    killed_at = None
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            sd = out / "samples"
            n = len(os.listdir(sd)) if sd.is_dir() else 0
            if n >= 2:
                proc.send_signal(signal.SIGKILL)
                killed_at = n
                break
            time.sleep(0.01)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:  # pragma: no cover
            os.killpg(proc.pid, signal.SIGKILL)
    assert killed_at is not None, f"run ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
    proc.stderr.close()
    # the workers die with their parent (PR_SET_PDEATHSIG): nothing writes after the kill
    time.sleep(0.5)
    left = sorted(p.name for p in (out / "samples").iterdir())
    assert 2 <= len(left) < 10 and not (out / "manifest.jsonl").exists()
    time.sleep(1.0)
    assert sorted(p.name for p in (out / "samples").iterdir()) == left
    deadline = time.monotonic() + 10
    while group_alive(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not group_alive(proc.pid), "worker processes survived their parent"

    r = run_cli(snapshot, args, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert f"{len(left)} already there" in r.stdout
    assert tree_hashes(out) == tree_hashes(ref)
    v = run_cli(snapshot, ["--verify", "-o", str(out), "--rerender", "1"], cwd=tmp_path)
    assert v.returncode == 0 and "OK" in v.stdout, v.stdout + v.stderr


def test_crash_at_every_commit_step_then_resume(tmp_path, snapshot, reference):
    """Kill the process (os._exit) inside a commit: between two file writes, after the last write
    before the rename, right after the rename, and before the manifest; each rerun continues and the
    last one ends with the uninterrupted dataset."""
    cfg, ref = reference
    out = tmp_path / "ds"
    args = ["--config", str(cfg), "-o", str(out), "--workers", "1", "--quiet"]
    for point in ("mid_sample:3", "before_rename:2", "after_rename:2", "before_manifest:1"):
        r = run_cli(snapshot, args, cwd=tmp_path, crash_at=point)
        assert r.returncode == 99, (point, r.stderr[-2000:])
        assert not (out / "manifest.jsonl").exists()
        for d in (out / "samples").iterdir():  # whatever is in samples/ is whole
            assert D._quick_check(d) is None, (point, d.name)
    r = run_cli(snapshot, args, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert tree_hashes(out) == tree_hashes(ref)


def test_ray_gives_the_same_dataset(tmp_path, snapshot, reference):
    pytest.importorskip("ray")
    cfg, ref = reference
    out = tmp_path / "ds"
    r = run_cli(snapshot, ["--config", str(cfg), "-o", str(out), "--ray", "local", "--workers", "2", "--quiet"],
                cwd=tmp_path, timeout=140, RAY_USAGE_STATS_ENABLED="0")
    assert r.returncode == 0, r.stderr[-3000:]
    assert tree_hashes(out) == tree_hashes(ref)


def test_missing_ray_is_a_clear_error(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *a, **k):
        if name == "ray":
            raise ImportError("no ray")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(CloudfitInputError, match=r"cloudfit\[ray\]"):
        D.generate(D.parse_config(small(dataset__num_samples=1)), tmp_path / "ds", ray_address="local",
                   progress=False)


# --------------------------------------------------------------------------------------------------
# PyTorch Dataset
# --------------------------------------------------------------------------------------------------


def test_torch_dataset_reads_images_labels_masks(reference, tmp_path):
    from cloudfit.imageio import read_exr
    from cloudfit.torch_dataset import CloudDataset

    _, ref = reference
    ds = CloudDataset(ref, labels=("medium_g", "sun_elevation_deg", "camera_position_km"),
                      aovs=("alpha", "depth", "mask", "components"))
    assert len(ds) == 10
    assert ds.label_names == ["medium_g", "sun_elevation_deg", "camera_position_km[0]", "camera_position_km[1]",
                              "camera_position_km[2]"]
    item = ds[3]
    labels = json.loads((ref / "samples" / "0000003" / "labels.json").read_text())
    assert item["id"] == "0000003" and item["image"].shape == (3, 20, 24) and item["image"].dtype == torch.float32
    assert item["labels"][0].item() == pytest.approx(labels["medium_g"], rel=1e-6)
    assert item["labels"][2:].tolist() == pytest.approx(labels["camera_position_km"], rel=1e-6)
    exr = read_exr(ref / "samples" / "0000003" / "image.exr")
    np.testing.assert_array_equal(item["image"].permute(1, 2, 0).numpy(), exr["RGB"])
    assert item["mask"].shape == item["alpha"].shape == item["depth"].shape == (1, 20, 24)
    assert float(item["mask"].mean()) == pytest.approx(labels["coverage"])
    assert "sun_single" in item["components"]
    assert ds.label_table.shape == (10, 5)

    # samples drawn with different multiple-scattering methods have different light paths: every item
    # carries the same component keys (zeros where a path was not computed), so they batch
    methods = {json.loads((ref / "samples" / f"{i:07d}" / "labels.json").read_text())["ms_method_chosen"]
               for i in range(10)}
    assert len(methods) > 1, methods
    comp_loader = torch.utils.data.DataLoader(CloudDataset(ref, aovs=("components",)), batch_size=10)
    comps = next(iter(comp_loader))["components"]
    assert "sun_diffusion" in comps and comps["sun_diffusion"].shape == (10, 3, 20, 24)

    loader = torch.utils.data.DataLoader(CloudDataset(ref, indices=[1, 4, 7]), batch_size=2, shuffle=False)
    batch = next(iter(loader))
    assert batch["image"].shape == (2, 3, 20, 24) and batch["labels"].shape[0] == 2 and batch["id"] == ["0000001", "0000004"]

    with pytest.raises(CloudfitInputError, match="not numeric"):
        CloudDataset(ref, labels=("cloud_type",))
    with pytest.raises(CloudfitInputError, match="unknown label"):
        CloudDataset(ref, labels=("g",))
    # an unfinished dataset: refused by default, readable on request
    part = tmp_path / "part"
    shutil.copytree(ref, part)
    (part / "manifest.jsonl").unlink()
    shutil.rmtree(part / "samples" / "0000006")
    with pytest.raises(CloudfitInputError, match="has not finished"):
        CloudDataset(part)
    assert len(CloudDataset(part, allow_incomplete=True)) == 9


def test_cli_print_config_round_trips(tmp_path, capsys):
    from cloudfit.cli import main

    assert main(["generate", "--print-config"]) == 0
    text = capsys.readouterr().out
    assert D.parse_config(tomllib.loads(text)).to_dict() == D.load_config(None).to_dict()
    ex = ROOT / "experiments" / "configs" / "dataset_example.toml"
    if ex.exists():
        D.load_config(ex)


def test_atmosphere_sky_sample_and_example_config():
    cfg = D.load_config(ROOT / "experiments" / "configs" / "dataset_example.toml",
                        {"sky.model": "atmosphere", "camera.width": 16, "camera.height": 16, "cloud.resolution": 16,
                         "cloud.mc_resolution": 16, "cloud.n_balls": [44, 50], "cloud.levels": 1,
                         "render.multiple_scattering": "none"})
    D._probe_scene(cfg)
    s = D.render_sample_files(cfg, 3, 1)
    assert s.labels["sky_model"] == "atmosphere" and "air_inscatter" in s.labels["components"]
    scene = tomllib.loads(s.files["scene.toml"].decode())
    assert scene["sky"]["model"] == "atmosphere"


def test_interrupted_manifest_writes_are_reported_and_cleaned(tmp_path, reference, caplog):
    """generate killed while writing manifest.jsonl / dataset.json leaves .*.tmp files: verify names
    them, a rerun removes them (they are the dataset's own) and verify passes again."""
    import shutil

    _, ref = reference
    out = tmp_path / "ds"
    shutil.copytree(ref, out)
    (out / ".manifest.jsonl.abc123.tmp").write_text("half a manifest")
    (out / ".dataset.json.def456.tmp").write_text("{")
    rep = D.verify(out)
    assert not rep.ok and any("interrupted writes" in p for p in rep.problems), rep.problems
    caplog.set_level(logging.INFO, logger="cloudfit")
    assert D.generate(D.parse_config(SMALL), out, workers=1, progress=False).rendered == 0
    assert not list(out.glob(".*.tmp")) and any("interrupted write" in line for line in caplog.messages)
    assert D.verify(out).ok
