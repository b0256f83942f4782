"""How many local worker processes a dataset job uses by default (a light module: the CLI's parser
reads it without importing the dataset machinery)."""

from __future__ import annotations

import os


def default_workers() -> int:
    """The CPUs this process may run on (at least 1)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover (not on Linux)
        return max(1, os.cpu_count() or 1)
