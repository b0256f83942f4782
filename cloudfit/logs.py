"""Library manners: logging and progress bars.

The library never prints. Each module logs to ``logging.getLogger(__name__)`` (children of the
``cloudfit`` logger, which carries a ``NullHandler`` so an application that configures nothing sees
nothing); each command of the command line runs inside :func:`cli_logging`, which sends ``INFO``
and above to stderr as ``[cloudfit] message``. Progress bars go through :func:`progress_bar`: off when asked,
when tqdm is missing, and when stderr is not a terminal (a notebook, a pipe, a log file), from the
CLI and the Python API alike.
"""

from __future__ import annotations

import contextlib
import logging
import sys

__all__ = ["cli_logging", "progress_bar"]

logging.getLogger("cloudfit").addHandler(logging.NullHandler())

class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is when a record is emitted (pytest's capture, a redirect)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


@contextlib.contextmanager
def cli_logging(level: int = logging.INFO):
    """For the duration of a command: the ``cloudfit`` loggers' records of ``level`` and above on
    stderr as ``[cloudfit] msg``, written through tqdm while a bar is drawn (so they do not tear it).
    The handler is removed afterwards, so a program that calls ``cloudfit.cli.main`` and then the
    library is not left printing."""
    root = logging.getLogger("cloudfit")
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("[cloudfit] %(message)s"))
    handler.setLevel(level)
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(min(level, old_level) if old_level else level)
    try:
        try:
            from tqdm.contrib.logging import logging_redirect_tqdm
        except ImportError:  # pragma: no cover - tqdm is a dependency
            yield
        else:
            with logging_redirect_tqdm(loggers=[root]):
                yield
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)


class _NullBar:
    n = 0

    def update(self, k: int = 1) -> None:
        self.n += k

    def set_postfix(self, *args, **kwargs) -> None:
        pass

    def set_description(self, *args, **kwargs) -> None:
        pass

    def close(self) -> None:
        pass


def progress_bar(total: int, desc: str, unit: str, *, initial: int = 0, enabled: bool = True, leave: bool = True):
    """A tqdm bar on stderr, or an object with the same ``update / set_postfix / close / n`` that
    draws nothing: when ``enabled`` is false, tqdm is not installed, or stderr is not a TTY."""
    if not enabled or not getattr(sys.stderr, "isatty", lambda: False)():
        bar = _NullBar()
        bar.n = initial
        return bar
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        bar = _NullBar()
        bar.n = initial
        return bar
    return tqdm(total=total, initial=initial, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True,
                smoothing=0.1, leave=leave)
