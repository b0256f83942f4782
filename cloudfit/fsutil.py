"""File-system helpers shared by the writers.

``tempfile.mkstemp`` creates files with mode 0600 whatever the umask; a file written through a
temporary name and moved into place would keep it, so datasets and images would be unreadable to
other users and services. ``publish_mode`` gives the temporary file the mode an ordinary ``open``
would have given it (0666 minus the umask) before it is moved into place."""

from __future__ import annotations

import contextlib
import os
import pathlib
import tempfile
import threading

_LOCK = threading.Lock()


def current_umask() -> int:
    with _LOCK:  # os.umask can only be read by setting it
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def publish_mode(path: str | os.PathLike) -> None:
    """chmod ``path`` to 0666 & ~umask (what ``open(path, "w")`` would create)."""
    os.chmod(path, 0o666 & ~current_umask())


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, fsync: bool = False, suffix: str | None = None):
    """The one atomic-write helper: yields a temporary path next to ``path`` (same directory, so the
    move is a rename); on success the file gets the umask's mode, optionally an fsync, and is moved
    onto ``path`` with ``os.replace``; on any exception (a kill's KeyboardInterrupt too) it is
    removed. A reader never sees a half-written file, and a killed writer leaves at most a
    ``.NAME.*`` temporary that ``cleanup_temporaries`` recognises."""
    target = pathlib.Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=suffix if suffix is not None else (target.suffix or ".tmp"),
                               dir=target.parent)
    os.close(fd)
    try:
        yield tmp
        if fsync:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        publish_mode(tmp)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_atomic(path: str | os.PathLike, data: bytes | str, *, fsync: bool = True) -> pathlib.Path:
    """Write ``data`` (str as UTF-8) to ``path`` through :func:`atomic_path`."""
    with atomic_path(path, fsync=fsync, suffix=".tmp") as tmp:
        with open(tmp, "wb") as f:
            f.write(data.encode("utf-8") if isinstance(data, str) else data)
    return pathlib.Path(path)
