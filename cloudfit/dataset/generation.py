"""``generate``: make or finish a dataset (validate, scan, render the missing samples with a runner,
commit each, write the manifest)."""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from cloudfit.dataset.config import DatasetConfig, parse_config
from cloudfit.dataset.runners import DatasetError, default_workers, make_runner
from cloudfit.dataset.sample import SampleFiles, code_version, render_sample_files
from cloudfit.dataset.sampling import _probe_scene, sample_id
from cloudfit.dataset.store import _dataset_lock, commit_sample, prepare_output, scan_samples, write_manifest
from cloudfit.errors import CloudfitInputError

_log = logging.getLogger(__name__)


@dataclass
class GenerateReport:
    out_dir: Path
    num_samples: int
    already_done: int
    rendered: int
    seconds: float
    stage_seconds: dict[str, float]

    @property
    def samples_per_minute(self) -> float:
        return 60.0 * self.rendered / self.seconds if self.seconds > 0 else float("nan")


def generate(cfg: DatasetConfig, out_dir: str | os.PathLike, workers: int | None = None, ray_address: str | None = None,
             progress: bool = True, allow_code_change: bool = False,
             on_sample: Callable[[SampleFiles], None] | None = None) -> GenerateReport:
    """Make (or finish) the dataset of ``cfg`` in ``out_dir``: validate the output before rendering,
    render the missing samples with ``workers`` local processes (1: in this process) or on Ray
    (``ray_address`` "local" starts a local Ray), commit each atomically, then write the manifest.
    ``on_sample(sample)`` is called after each commit (e.g. for timing)."""
    workers = default_workers() if workers is None else int(workers)
    if workers < 1:
        raise CloudfitInputError("invalid worker count", key="--workers", expected=">= 1", got=workers)
    n = cfg.dataset.num_samples
    # a dry draw of sample 0's scene description catches config/scene mismatches before rendering
    _probe_scene(cfg)
    root = prepare_output(out_dir, cfg, allow_code_change)
    with _dataset_lock(root):
        # temporary files of a run killed while writing the manifest or dataset.json are ours: remove
        for stale in list(root.glob(".manifest.jsonl.*.tmp")) + list(root.glob(".manifest.parquet.*.tmp")) \
                + list(root.glob(".dataset.json.*.tmp")):
            with contextlib.suppress(FileNotFoundError):
                stale.unlink()
            _log.info(f"{root}: removed {stale.name}, left by an interrupted write")
        done = scan_samples(root, n, repair=True)
        todo = [i for i in range(n) if i not in done]
        if todo:  # the manifest exists only while the dataset is complete
            for name in ("manifest.jsonl", "manifest.parquet"):
                with contextlib.suppress(FileNotFoundError):
                    (root / name).unlink()
        _log.info(f"{root}: {len(done)} of {n} samples present, rendering {len(todo)}"
            + (f" on Ray ({ray_address})" if ray_address else f" with {workers} worker(s)" if todo else ""))
        t0 = time.perf_counter()
        stages: dict[str, float] = {}
        if todo:
            results: Iterable[SampleFiles] = make_runner(workers, ray_address, len(todo)).run(cfg, todo)
            bar = _progress(n, len(done), progress)
            mine = code_version()["source_sha256"]
            try:
                for s in results:
                    if s.code_sha256 != mine:
                        raise DatasetError(f"sample {s.id} was rendered by different cloudfit code ({s.code_sha256[:12]} vs "
                                           f"{mine[:12]} here); install the same version on every worker")
                    tc = time.perf_counter()
                    commit_sample(root, s, fsync=cfg.output.fsync)
                    s.timings["commit"] = time.perf_counter() - tc
                    for k, v in s.timings.items():
                        stages[k] = stages.get(k, 0.0) + v
                    bar.update(1)
                    if on_sample is not None:
                        on_sample(s)
            finally:
                bar.close()
        seconds = time.perf_counter() - t0
        missing = [i for i in range(n) if not (root / "samples" / sample_id(i) / "sample.json").is_file()]
        if missing:  # pragma: no cover - defensive
            raise DatasetError(f"{len(missing)} samples missing after the run (first {sample_id(missing[0])})")
        write_manifest(root, n, fsync=cfg.output.fsync)
        shutil.rmtree(root / ".tmp", ignore_errors=True)
    if todo:
        per = ", ".join(f"{k} {v / len(todo):.3f} s" for k, v in stages.items())
        _log.info(f"rendered {len(todo)} samples in {seconds:.1f} s ({60 * len(todo) / max(seconds, 1e-9):.1f} samples/min); "
            f"per sample (summed over workers): {per}")
    return GenerateReport(root, n, len(done), len(todo), seconds, stages)


def _progress(total: int, initial: int, enabled: bool):
    from cloudfit.logs import progress_bar

    return progress_bar(total, "generate", "sample", initial=initial, enabled=enabled)


def render_sample(config: DatasetConfig | dict, global_seed: int, index: int, out_dir: str | os.PathLike) -> Path:
    """Render sample ``index`` and commit it atomically to ``out_dir/samples/<id>``."""
    cfg = config if isinstance(config, DatasetConfig) else parse_config(config)
    return commit_sample(out_dir, render_sample_files(cfg, global_seed, index), fsync=cfg.output.fsync)
