"""Memory budget: estimate what a request will allocate *before* allocating it, and refuse with one
line when the estimate is above the limit.

The limit is ``CLOUDFIT_MAX_MEMORY_GB`` (environment, GiB; default 8, about a third of a 24 GiB
machine): a request above it raises ``MemoryBudgetError`` naming the estimate, the limit and the
setting that lowers the request, instead of growing until the operating system kills the process.
The estimates are upper-bound style counts of the large arrays (elements x bytes x the number of
live copies the forward and backward passes keep), not measurements; they are meant to catch
requests that are 10x too large, not to predict peak memory to the byte.
"""

from __future__ import annotations

import os

GIB = 1024.0 ** 3
DEFAULT_LIMIT_GB = 8.0
ENV = "CLOUDFIT_MAX_MEMORY_GB"


class MemoryBudgetError(ValueError):
    """A request whose estimated memory is above the limit (one readable line)."""


def memory_limit_bytes() -> float:
    """The limit in bytes (``CLOUDFIT_MAX_MEMORY_GB``, default 8 GiB)."""
    raw = os.environ.get(ENV)
    if raw is None or raw.strip() == "":
        return DEFAULT_LIMIT_GB * GIB
    try:
        value = float(raw)
    except ValueError:
        raise MemoryBudgetError(f"{ENV} must be a number of GiB, got {raw!r}") from None
    if not value > 0 or value != value or value == float("inf"):
        raise MemoryBudgetError(f"{ENV} must be a positive finite number of GiB, got {raw!r}")
    return value * GIB


def check_memory(estimate_bytes: float, what: str, setting: str) -> None:
    """Raise ``MemoryBudgetError`` when ``estimate_bytes`` exceeds the limit.

    Args:
        estimate_bytes: the request's estimated memory (bytes).
        what: what would be allocated, e.g. "the ray march (2.1e9 segments x 20 channels)".
        setting: the setting(s) that make the request smaller, e.g. "raise render.step_voxels".
    """
    limit = memory_limit_bytes()
    if estimate_bytes > limit:
        raise MemoryBudgetError(
            f"{what} needs about {estimate_bytes / GIB:.1f} GiB, above the memory limit of {limit / GIB:.1f} GiB; "
            f"{setting}, or raise the limit with {ENV}=<GiB>")
