"""File-system helpers shared by the writers.

``tempfile.mkstemp`` creates files with mode 0600 whatever the umask; a file written through a
temporary name and moved into place would keep it, so datasets and images would be unreadable to
other users and services. ``publish_mode`` gives the temporary file the mode an ordinary ``open``
would have given it (0666 minus the umask) before it is moved into place."""

from __future__ import annotations

import os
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
