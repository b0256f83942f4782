"""The dataset directory: atomic sample commits, dataset.json, the scan of committed samples
(repair on resume), the manifest, the run lock and verification."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import logging
import os
import secrets
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from cloudfit.dataset.config import DatasetConfig, parse_config
from cloudfit.dataset.sample import SAMPLE_FILES, SampleFiles, _json_bytes, code_version, render_sample_files
from cloudfit.dataset.sampling import ID_DIGITS, sample_id
from cloudfit.errors import CloudfitInputError
from cloudfit.fsutil import write_atomic

FORMAT_VERSION = 1

_log = logging.getLogger(__name__)

# Fault injection, for tests only: tests/test_dataset.py sets ``_fault_hook`` (in a subprocess it
# starts) to a function that kills the process at a chosen pass through a point of a commit:
# "mid_sample" (after each file write), "before_rename", "after_rename", "before_manifest". Nothing
# in cloudfit sets it; while it is None (always, outside such a test) ``_fault`` does nothing.
_fault_hook: Callable[[str], None] | None = None


def _fault(point: str) -> None:
    if _fault_hook is not None:
        _fault_hook(point)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def commit_sample(out_dir: str | os.PathLike, sample: SampleFiles, fsync: bool = True) -> Path:
    """Write a rendered sample into ``out_dir/.tmp/<id>-<pid>-<random>`` (sample.json with the
    files' SHA-256 last) and rename it atomically to ``out_dir/samples/<id>``. If that sample is
    already there (another process made it), keep it and drop this copy."""
    root = Path(out_dir)
    final = root / "samples" / sample.id
    tmp_root = root / ".tmp"
    tmp_root.mkdir(parents=True, exist_ok=True)
    (root / "samples").mkdir(parents=True, exist_ok=True)
    tmp = tmp_root / f"{sample.id}-{os.getpid()}-{secrets.token_hex(4)}"
    tmp.mkdir()
    record = {"format": FORMAT_VERSION, "id": sample.id, "index": sample.index, "code_sha256": sample.code_sha256,
              "files": {}}
    try:
        for name in sorted(sample.files):
            data = sample.files[name]
            with open(tmp / name, "wb") as f:
                f.write(data)
                if fsync:
                    f.flush()
                    os.fsync(f.fileno())
            record["files"][name] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
            _fault("mid_sample")
        meta = _json_bytes(record)
        with open(tmp / "sample.json", "wb") as f:
            f.write(meta)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        if fsync:
            _fsync_dir(tmp)
        _fault("before_rename")
        try:
            os.replace(tmp, final)
        except OSError:
            if final.is_dir() and _quick_check(final) is None:
                shutil.rmtree(tmp, ignore_errors=True)
                return final
            raise
        if fsync:
            _fsync_dir(final.parent)
        _fault("after_rename")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def _dataset_record(cfg: DatasetConfig) -> dict:
    return {"format": "cloudfit-dataset", "format_version": FORMAT_VERSION, "config": cfg.to_dict(),
            "code_version": code_version(),
            "files_per_sample": [n for n in SAMPLE_FILES if cfg.output.png or n not in ("image.png", "mask.png")]
            + ["sample.json"],
            "layout": "samples/<id>/ with id = index zero-padded to 7 digits; manifest.jsonl lists them in index order"}


def _config_without_count(d: dict) -> dict:
    d = json.loads(json.dumps(d))
    d.get("dataset", {}).pop("num_samples", None)
    return d


def prepare_output(out_dir: str | os.PathLike, cfg: DatasetConfig, allow_code_change: bool = False) -> Path:
    """Check (before any rendering) that ``out_dir`` can hold this dataset: writable, and either new
    or made by the same config (``num_samples`` may grow) and code. Creates it and writes dataset.json."""
    root = Path(out_dir)
    if root.exists() and not root.is_dir():
        raise CloudfitInputError("the dataset output is not a directory", file=str(root), fix="choose a new directory with -o")
    try:
        root.mkdir(parents=True, exist_ok=True)
        probe = root / f".write-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise CloudfitInputError(f"cannot write the dataset here ({exc.strerror or exc})", file=str(root),
                                 fix="choose a writable directory with -o") from None
    rec = _dataset_record(cfg)
    meta = root / "dataset.json"
    if meta.exists():
        try:
            old = json.loads(meta.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise CloudfitInputError(f"unreadable dataset.json ({exc})", file=str(meta),
                                     fix="delete the directory or choose another") from None
        if old.get("format") != "cloudfit-dataset":
            raise CloudfitInputError("not a cloudfit dataset", file=str(meta))
        if _config_without_count(old.get("config", {})) != _config_without_count(rec["config"]):
            raise CloudfitInputError("this directory holds a dataset made with a different config", file=str(meta),
                                     fix="use the same config (only dataset.num_samples may grow) or a new -o directory")
        n_old = old["config"]["dataset"]["num_samples"]
        if cfg.dataset.num_samples < n_old:
            raise CloudfitInputError("the dataset already has more samples", file=str(meta), key="dataset.num_samples",
                                     expected=f">= {n_old}", got=cfg.dataset.num_samples)
        if old.get("code_version") != rec["code_version"] and not allow_code_change:
            diff = sorted(k for k in set(old.get("code_version", {})) | set(rec["code_version"])
                          if old.get("code_version", {}).get(k) != rec["code_version"].get(k))
            raise CloudfitInputError("this dataset was made by different code (" + ", ".join(diff) + "); new samples "
                                     "would not match the old ones bit for bit", file=str(meta),
                                     fix="use the same code, a new -o directory, or --allow-code-change")
        if old.get("code_version") != rec["code_version"]:
            rec["code_version"] = old["code_version"]  # keep the record of the code that made the first samples
            rec["code_version_resumed_with"] = code_version()
    data = _json_bytes(rec)
    if not meta.exists() or meta.read_bytes() != data:
        write_atomic(meta, data)
    return root


def _quick_check(sample_dir: Path, hashes: bool = False) -> str | None:
    """None when a committed sample looks whole: sample.json readable, every file of the right size
    and, with ``hashes``, of the recorded SHA-256 (a corrupted file of the same size)."""
    try:
        rec = json.loads((sample_dir / "sample.json").read_text(encoding="utf-8"))
        for name, info in rec["files"].items():
            if (sample_dir / name).stat().st_size != info["bytes"]:
                return f"{name}: wrong size"
            if hashes and _sha256_file(sample_dir / name) != info["sha256"]:
                return f"{name}: SHA-256 differs from sample.json (corrupted)"
        if rec["id"] != sample_dir.name:
            return "sample.json id differs from the directory name"
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return f"sample.json: {exc}"
    return None


def _is_ours(sample_dir: Path) -> bool:
    """A directory cloudfit wrote: its sample.json parses and names this sample."""
    try:
        rec = json.loads((sample_dir / "sample.json").read_text(encoding="utf-8"))
        return isinstance(rec, dict) and rec.get("id") == sample_dir.name and isinstance(rec.get("files"), dict)
    except (OSError, ValueError):
        return False


def _is_sample_name(name: str) -> bool:
    return len(name) == ID_DIGITS and name.isdigit()


def scan_samples(root: Path, num_samples: int, repair: bool = True) -> set[int]:
    """Indices of the whole samples under ``root/samples`` (every file checked against its SHA-256);
    with ``repair`` removes ``.tmp`` and broken sample directories that cloudfit wrote (they are
    rendered again). A directory with a sample's name but no sample.json of that sample is not
    ours: it is moved to ``root/unrecognised/`` (never deleted) and logged. Other entries of
    ``samples/`` are logged and left alone."""
    tmp_root = root / ".tmp"
    if repair and tmp_root.exists():
        stale = list(tmp_root.iterdir())
        if stale:
            _log.info(f"removing {len(stale)} unfinished sample(s) left in {tmp_root}")
        shutil.rmtree(tmp_root, ignore_errors=True)
    done: set[int] = set()
    sdir = root / "samples"
    if not sdir.is_dir():
        return done
    for entry in sorted(os.scandir(sdir), key=lambda e: e.name):
        if not _is_sample_name(entry.name):
            _log.info(f"samples/{entry.name} is not a cloudfit sample; left alone")
            continue
        idx = int(entry.name)
        problem = _quick_check(Path(entry.path), hashes=True)
        if problem is None:
            if idx < num_samples:
                done.add(idx)
            continue
        if repair and not _is_ours(Path(entry.path)):
            keep = root / "unrecognised"
            keep.mkdir(exist_ok=True)
            dest = keep / f"{entry.name}-{secrets.token_hex(4)}"
            os.replace(entry.path, dest)
            _log.info(f"samples/{entry.name} has no sample.json of that sample ({problem}); not cloudfit's: moved to {dest} "
                f"(inspect and delete it); rendering sample {entry.name}")
            continue
        if repair:
            _log.info(f"sample {entry.name} is broken ({problem}); rendering it again")
            tmp_root.mkdir(exist_ok=True)
            trash = tmp_root / f"broken-{entry.name}-{secrets.token_hex(4)}"
            os.replace(entry.path, trash)
            shutil.rmtree(trash, ignore_errors=True)
    return done


def _manifest_row(root: Path, idx: int) -> dict:
    sid = sample_id(idx)
    d = root / "samples" / sid
    meta = (d / "sample.json").read_bytes()
    rec = json.loads(meta)
    labels = json.loads((d / "labels.json").read_text(encoding="utf-8"))
    return {"id": sid, "index": idx, "seed": [labels["seed"][0], idx], "path": f"samples/{sid}",
            "sample_json_sha256": hashlib.sha256(meta).hexdigest(),
            "files": {k: v["sha256"] for k, v in rec["files"].items()}, "labels": labels}


def write_manifest(root: Path, num_samples: int, fsync: bool = True) -> Path:
    """Derive the manifest from the sample directories (index order) and write it atomically:
    manifest.jsonl always, manifest.parquet (flat label columns) when pyarrow is installed."""
    rows = [_manifest_row(root, i) for i in range(num_samples)]
    text = "".join(json.dumps(r, sort_keys=True, separators=(",", ":"), allow_nan=False) + "\n" for r in rows)
    _fault("before_manifest")
    path = root / "manifest.jsonl"
    _write_parquet(root, rows, fsync)
    write_atomic(path, text, fsync=fsync)  # last: a present manifest.jsonl means a complete dataset
    return path


def _write_parquet(root: Path, rows: list[dict], fsync: bool) -> None:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:  # pragma: no cover - pyarrow is optional
        return
    cols: dict[str, list] = {"id": [], "index": [], "global_seed": [], "path": [], "sample_json_sha256": []}
    label_keys = [k for k in rows[0]["labels"] if k not in ("id", "index", "seed")] if rows else []
    for k in label_keys:
        cols[k] = []
    for r in rows:
        cols["id"].append(r["id"])
        cols["index"].append(r["index"])
        cols["global_seed"].append(r["seed"][0])
        cols["path"].append(r["path"])
        cols["sample_json_sha256"].append(r["sample_json_sha256"])
        for k in label_keys:
            cols[k].append(r["labels"].get(k))
    buf = io.BytesIO()
    pq.write_table(pa.table(cols), buf, compression="zstd")
    write_atomic(root / "manifest.parquet", buf.getvalue(), fsync=fsync)


def read_manifest(root: str | os.PathLike) -> list[dict]:
    """The rows of ``root/manifest.jsonl`` (id, index, seed, path, sample_json_sha256, files, labels)."""
    p = Path(root) / "manifest.jsonl"
    if not p.is_file():
        raise CloudfitInputError("no manifest: the dataset is missing or its generation has not finished", file=str(p),
                                 fix="run cloudfit generate again with the same config and -o to finish it")
    rows = []
    for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1):
        try:
            rows.append(json.loads(line))
        except ValueError:
            raise CloudfitInputError("manifest line is not JSON", file=str(p), key=f"line {n}") from None
    return rows


@contextlib.contextmanager
def _dataset_lock(root: Path) -> Iterator[None]:
    """Exclusive lock on the dataset directory: a second concurrent run fails at once."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    fd = os.open(root, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise CloudfitInputError("another cloudfit generate is writing this dataset", file=str(root),
                                     fix="wait for it to finish or use another -o directory") from None
        yield
    finally:
        os.close(fd)


@dataclass
class VerifyReport:
    problems: list[str]
    samples: int
    files: int
    rerendered: list[int]
    notes: list[str] = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def verify(out_dir: str | os.PathLike, rerender: int = 0, rerender_seed: int | None = None) -> VerifyReport:
    """Check a dataset: dataset.json, the manifest against ``samples/`` (no missing, extra or
    duplicate sample), every file's SHA-256 against sample.json and the manifest, and re-render
    ``rerender`` randomly chosen samples to prove their files are reproduced bit for bit."""
    root = Path(out_dir)
    problems: list[str] = []
    notes: list[str] = []
    meta = root / "dataset.json"
    if not meta.is_file():
        raise CloudfitInputError("not a cloudfit dataset (no dataset.json)", file=str(root))
    rec = json.loads(meta.read_text(encoding="utf-8"))
    cfg = parse_config(rec["config"], file=str(meta))
    n = cfg.dataset.num_samples
    try:
        rows = read_manifest(root)
    except CloudfitInputError as exc:
        return VerifyReport([str(exc)], 0, 0, [], notes)
    if [r.get("index") for r in rows] != list(range(n)):
        idx = [r.get("index") for r in rows]
        dup = sorted({i for i in idx if idx.count(i) > 1})
        miss = sorted(set(range(n)) - set(idx))
        problems.append(f"manifest: expected indices 0..{n - 1} in order, got {len(rows)} rows"
                        + (f", duplicates {dup[:5]}" if dup else "") + (f", missing {miss[:5]}" if miss else ""))
    present = {e.name for e in os.scandir(root / "samples")} if (root / "samples").is_dir() else set()
    extra = sorted(present - {sample_id(i) for i in range(n)})
    if extra:
        problems.append(f"samples/: {len(extra)} entries not in the manifest: {extra[:5]}")
    if (root / ".tmp").exists() and any((root / ".tmp").iterdir()):
        problems.append(".tmp/ holds unfinished samples (a run is in progress or was killed)")
    stale = sorted(p.name for p in root.glob(".*.tmp") if p.is_file())
    if stale:
        problems.append(f"interrupted writes left {stale[:5]} (a rerun of generate removes them)")
    nfiles = 0
    for r in rows:
        d = root / r["path"]
        sj = d / "sample.json"
        if not sj.is_file():
            problems.append(f"{r['path']}: missing sample.json")
            continue
        if _sha256_file(sj) != r["sample_json_sha256"]:
            problems.append(f"{r['path']}/sample.json: SHA-256 differs from the manifest")
        srec = json.loads(sj.read_text(encoding="utf-8"))
        listed = set(srec["files"])
        on_disk = {e.name for e in os.scandir(d)} - {"sample.json"}
        for name in sorted(on_disk - listed):
            problems.append(f"{r['path']}/{name}: file not listed in sample.json")
        for name, info in sorted(srec["files"].items()):
            f = d / name
            nfiles += 1
            if not f.is_file():
                problems.append(f"{r['path']}/{name}: missing")
            elif f.stat().st_size != info["bytes"] or _sha256_file(f) != info["sha256"]:
                problems.append(f"{r['path']}/{name}: SHA-256 differs from sample.json (corrupted or edited)")
            if r["files"].get(name) != info["sha256"]:
                problems.append(f"{r['path']}/{name}: SHA-256 in the manifest differs from sample.json")
        try:
            labels = json.loads((d / "labels.json").read_text(encoding="utf-8"))
            if labels != r["labels"]:
                problems.append(f"{r['path']}/labels.json: differs from the manifest")
        except (OSError, ValueError):
            pass
    chosen: list[int] = []
    if rerender > 0 and rows:
        rng = np.random.default_rng(rerender_seed)
        chosen = sorted(int(i) for i in rng.choice(len(rows), size=min(rerender, len(rows)), replace=False))
        code_differs = rec.get("code_version", {}).get("source_sha256") != code_version()["source_sha256"]
        if code_differs:
            notes.append("re-render: this code differs from the code that made the dataset (dataset.json "
                         "code_version), so re-rendered files need not match")
        for i in chosen:
            _log.info(f"re-rendering sample {sample_id(i)}")
            s = render_sample_files(cfg, cfg.dataset.seed, i)
            for name, data in sorted(s.files.items()):
                want = rows[i]["files"].get(name)
                if hashlib.sha256(data).hexdigest() != want:
                    why = " (the code changed since the dataset was made)" if code_differs else ""
                    problems.append(f"samples/{sample_id(i)}/{name}: re-rendered bytes differ{why}")
    return VerifyReport(problems, len(rows), nfiles, chosen, notes)
