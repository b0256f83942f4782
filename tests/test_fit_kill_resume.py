"""A fit killed with SIGKILL at random moments (during iterations and checkpoint writes alike) and
resumed each time ends byte-identical to an uninterrupted fit: same fitted scene file."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time

import pytest
import tomli_w

from cloudfit.fit.targets import random_cloud_scene


def _cmd(target, scene, out, resume):
    c = [sys.executable, "-m", "cloudfit.cli", "fit", str(target), "--scene", str(scene), "-o", str(out), "--quiet",
         "--iters", "8,8", "--set", "model=scene", "--set", "checkpoint_every=1", "--set", "uncertainty=false",
         "--set", "poor_fit_rmse=0"]
    return c + (["--resume"] if resume else [])


@pytest.mark.timeout(600)
def test_random_kills_resume_to_identical_scene(tmp_path):
    from cloudfit.cli import main

    scene = random_cloud_scene(5, n_balls=2, size=16, resolution=12)
    (tmp_path / "s.toml").write_text(tomli_w.dumps(scene))
    assert main(["render", str(tmp_path / "s.toml"), "-o", str(tmp_path / "t.exr")]) == 0
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    ref = tmp_path / "ref"
    t0 = time.perf_counter()
    subprocess.run(_cmd(tmp_path / "t.exr", tmp_path / "s.toml", ref, False), env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    duration = time.perf_counter() - t0
    run = tmp_path / "run"
    rng = random.Random(7)
    kills = 0
    for k in range(4):
        p = subprocess.Popen(_cmd(tmp_path / "t.exr", tmp_path / "s.toml", run, k > 0), env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(rng.uniform(0.35, 0.9) * duration)
        if p.poll() is None:
            p.send_signal(signal.SIGKILL)
            kills += 1
        p.wait()
    subprocess.run(_cmd(tmp_path / "t.exr", tmp_path / "s.toml", run, True), env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    assert kills >= 2
    assert (run / "fitted_scene.toml").read_bytes() == (ref / "fitted_scene.toml").read_bytes()
    assert not list(run.glob(".checkpoint.pt.*")) and not (run / "checkpoint.pt").exists()
