"""Runners: where samples render. ``InProcessRunner`` (this process), ``ProcessPoolRunner`` (local
``spawn`` processes) and ``RayRunner`` (a Ray cluster) share one interface, ``Runner.run(cfg, todo)``,
and all call the same ``render_sample_files``. The functions the pool and Ray run in other processes
(``_worker_init``, ``_worker_render``, ``_ray_render``) are module-level, so they pickle by name
(``cloudfit.dataset.runners``) and the workers import them."""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path
from typing import Any, Iterator

from cloudfit.dataset.config import DatasetConfig
from cloudfit.dataset.sample import SampleFiles, render_sample_files
from cloudfit.dataset.sampling import sample_id
from cloudfit.dataset.workers import default_workers as default_workers  # re-exported
from cloudfit.errors import CloudfitInputError


class DatasetError(RuntimeError):
    """A run failed (a sample's render raised, a worker died); committed samples stay valid."""


_THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _worker_init() -> None:
    """Pool worker start: one thread, and die with the coordinating process (Linux)."""
    for k in _THREAD_ENV:
        os.environ[k] = "1"
    if sys.platform.startswith("linux"):
        try:
            import ctypes
            import signal

            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # pragma: no cover
            pass
    import torch

    torch.set_num_threads(1)


def _worker_render(config_dict: dict, global_seed: int, index: int) -> SampleFiles:
    return render_sample_files(config_dict, global_seed, index)


@contextlib.contextmanager
def _single_thread_env() -> Iterator[None]:
    old = {k: os.environ.get(k) for k in _THREAD_ENV}
    for k in _THREAD_ENV:
        os.environ[k] = "1"
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class Runner:
    """Where samples render. ``run(cfg, todo)`` renders the samples ``todo`` of ``cfg`` and yields
    each one's ``SampleFiles`` as it is ready (any order); the coordinating process commits them, so a
    runner never writes into the dataset. A failed sample raises ``DatasetError`` (or the
    ``CloudfitInputError`` of a bad setup) from the iteration."""

    def run(self, cfg: DatasetConfig, todo: list[int]) -> Iterator[SampleFiles]:  # pragma: no cover - interface
        raise NotImplementedError


class InProcessRunner(Runner):
    """Renders in the calling process, one sample after the other (no start-up cost)."""

    def run(self, cfg: DatasetConfig, todo: list[int]) -> Iterator[SampleFiles]:
        for i in todo:
            yield render_sample_files(cfg, cfg.dataset.seed, i)


class ProcessPoolRunner(Runner):
    """``workers`` local processes (``spawn``, one thread each, dying with the coordinator); at most
    2 x workers samples in flight."""

    def __init__(self, workers: int):
        self.workers = workers

    def run(self, cfg: DatasetConfig, todo: list[int]) -> Iterator[SampleFiles]:
        import concurrent.futures as cf
        import multiprocessing as mp

        workers = self.workers
        cfg_dict = cfg.to_dict()
        seed = cfg.dataset.seed
        with _single_thread_env():
            pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_worker_init)
        try:
            pending: dict[cf.Future, int] = {}
            it = iter(todo)
            window = 2 * workers

            def top_up() -> None:
                while len(pending) < window:
                    i = next(it, None)
                    if i is None:
                        return
                    with _single_thread_env():
                        pending[pool.submit(_worker_render, cfg_dict, seed, i)] = i

            top_up()
            while pending:
                done, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
                for fut in done:
                    i = pending.pop(fut)
                    try:
                        yield fut.result()
                    except cf.process.BrokenProcessPool as exc:
                        raise DatasetError(f"a worker process died while rendering sample {sample_id(i)} ({exc})") from None
                    except CloudfitInputError:
                        raise
                    except Exception as exc:
                        raise DatasetError(f"sample {sample_id(i)} failed: {type(exc).__name__}: {exc}") from exc
                top_up()
        finally:
            pool.shutdown(wait=False, cancel_futures=True)


def _ray_render(config_dict: dict, global_seed: int, index: int) -> SampleFiles:
    import torch

    torch.set_num_threads(1)
    return render_sample_files(config_dict, global_seed, index)


def _source_root() -> Path | None:
    """The directory holding ``cloudfit/`` and ``forward/`` when cloudfit runs from a source checkout
    (also an editable install, or ``PYTHONPATH``); None when it is installed in a site-packages
    directory, where every Ray node imports its own installed copy."""
    import cloudfit

    pkg = Path(cloudfit.__file__).resolve().parent
    if {"site-packages", "dist-packages"} & set(pkg.parts):
        return None
    return pkg.parent


def _ray_runtime_env() -> dict[str, Any]:
    """Ray's ``runtime_env``: one thread per worker and, from a source checkout, the checkout as the
    ``working_dir`` so that workers import the same code (as ``cloudfit.fit.batch`` does)."""
    env: dict[str, Any] = {"env_vars": {k: "1" for k in _THREAD_ENV}}
    root = _source_root()
    if root is not None:
        env["working_dir"] = str(root)
        env["excludes"] = ["out", ".git", "docs", "tests"]
    return env


class RayRunner(Runner):
    """One ``ray.remote(num_cpus=1)`` task per sample on the Ray cluster at ``address`` ("local"
    starts one here with ``workers`` CPUs); the tasks return the files to the driver. Ray is started
    (and shut down) here unless it is already initialised."""

    def __init__(self, address: str, workers: int | None = None):
        self.address = address
        self.workers = workers

    def run(self, cfg: DatasetConfig, todo: list[int]) -> Iterator[SampleFiles]:
        try:
            import ray
        except ImportError:
            raise CloudfitInputError("--ray needs Ray", key="--ray", fix='pip install "cloudfit[ray]"') from None
        address, workers = self.address, self.workers
        started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                      "runtime_env": _ray_runtime_env()}
            if address in ("local", ""):
                if workers:
                    kwargs["num_cpus"] = workers
                ray.init(**kwargs)
            else:
                ray.init(address=address, **kwargs)
            started = True
        try:
            task = ray.remote(num_cpus=1, max_retries=2)(_ray_render)
            cfg_ref = ray.put(cfg.to_dict())
            window = max(2 * int(ray.cluster_resources().get("CPU", 1)), 2)
            it = iter(todo)
            pending: dict[Any, int] = {}

            def top_up() -> None:
                while len(pending) < window:
                    i = next(it, None)
                    if i is None:
                        return
                    pending[task.remote(cfg_ref, cfg.dataset.seed, i)] = i

            top_up()
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    i = pending.pop(ref)
                    try:
                        yield ray.get(ref)
                    except Exception as exc:
                        raise DatasetError(f"sample {sample_id(i)} failed on Ray: {type(exc).__name__}: {exc}") from exc
                top_up()
        finally:
            if started:
                ray.shutdown()


def make_runner(workers: int, ray_address: str | None, n_todo: int) -> Runner:
    """Ray when ``ray_address`` is given, else this process for ``workers`` 1 or a single sample, else
    a pool of ``min(workers, n_todo)`` processes."""
    if ray_address:
        return RayRunner(ray_address, workers)
    if workers == 1 or n_todo == 1:
        return InProcessRunner()
    return ProcessPoolRunner(min(workers, n_todo))


