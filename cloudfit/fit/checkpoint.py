"""Atomic checkpoints and resume.

A checkpoint is one file, ``OUTDIR/checkpoint.pt`` (``torch.save`` of a dict of tensors and plain
Python types only: no numpy arrays, no bytes, no objects), written under a
temporary name and moved into place with ``os.replace`` so a fit killed mid-write leaves the
previous checkpoint intact. It holds everything the fit loop needs to continue exactly where it
stopped: the stage and iteration, the unconstrained vector and its layout, the fixed base state,
the optimizer state (Adam moments and step, L-BFGS history, or the optimistix solver state's
array leaves), the loss history, the grow/prune log, the time used so far and a fingerprint of the
target and options (a checkpoint of another fit is refused).

Security: a checkpoint is data, never code. It is read with ``torch.load(weights_only=True)``, whose
unpickler accepts only tensors and plain containers, so a crafted file cannot run anything; the
version and the fingerprint are checked before any of its content is used.

Determinism: the fit is deterministic on CPU (no random numbers after initialisation, torch's
CPU kernels used here are deterministic), so a resumed fit ends where an uninterrupted one does;
a time limit is the only stop that is not reproducible (elapsed time is carried over).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path

import numpy as np
import torch

from cloudfit.errors import CloudfitInputError

CHECKPOINT_NAME = "checkpoint.pt"
VERSION = 1


def fingerprint(target_image: np.ndarray, options: dict, extra: dict | None = None) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(target_image, dtype=np.float32).tobytes())
    ignore = ("checkpoint_every", "time_limit_s")
    h.update(json.dumps({k: v for k, v in options.items() if k not in ignore}, sort_keys=True, default=str).encode())
    if extra:
        h.update(json.dumps(extra, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def save_checkpoint(path: str | Path, data: dict) -> Path:
    """Write ``data`` (tensors and plain Python types) atomically to ``path``."""
    from cloudfit.imageio import atomic_path

    data = dict(data, version=VERSION)
    with atomic_path(path) as tmp:
        torch.save(data, tmp)
    return Path(path)


def load_checkpoint(path: str | Path, expect_fingerprint: str | None = None) -> dict:
    p = Path(path)
    if not p.is_file():
        raise CloudfitInputError("no checkpoint to resume from", file=str(p), fix="run without --resume first")
    try:
        data = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:
        first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        raise CloudfitInputError(f"unreadable or unsafe checkpoint ({first})", file=str(p),
                                 fix="delete it and start again") from None
    if not isinstance(data, dict):
        raise CloudfitInputError("not a cloudfit checkpoint", file=str(p), expected="a dict", got=type(data).__name__,
                                 fix="delete it and start again")
    if data.get("version") != VERSION:
        raise CloudfitInputError("checkpoint from another version", file=str(p), expected=str(VERSION),
                                 got=data.get("version"))
    if expect_fingerprint is not None and data.get("fingerprint") != expect_fingerprint:
        raise CloudfitInputError("checkpoint belongs to another fit (different target or options)", file=str(p),
                                 fix="use the same target and options, or another output directory")
    return data


def serialise_pytree(tree) -> torch.Tensor:
    """Array leaves of a JAX pytree (an optimistix solver state) as a uint8 tensor (equinox's leaf
    serialisation: numpy ``.npy`` records, no pickled objects)."""
    import equinox as eqx

    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, eqx.filter(tree, eqx.is_array))
    return torch.frombuffer(bytearray(buf.getvalue()), dtype=torch.uint8).clone()


def deserialise_pytree(data: torch.Tensor, like):
    """Inverse of ``serialise_pytree`` into a template with the same structure."""
    import equinox as eqx

    raw = data.numpy().tobytes() if isinstance(data, torch.Tensor) else bytes(data)
    arrays, static = eqx.partition(like, eqx.is_array)
    arrays = eqx.tree_deserialise_leaves(io.BytesIO(raw), arrays)
    return eqx.combine(arrays, static)


def remove_checkpoint(path: str | Path) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
