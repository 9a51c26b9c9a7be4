"""Error base shared by the edges (configuration and file readers), and the memory bound
that sizes are checked against before anything is allocated."""

from __future__ import annotations

import os

__all__ = ["OneLineError", "MemoryBoundError", "memory_limit", "check_memory"]


class OneLineError(ValueError):
    """Bad input whose message is one line, whatever a wrapped parser message looked like:
    the CLIs print it as a single error line (exit status 2)."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


class MemoryBoundError(OneLineError):
    """A size (grid, placement, point count) would need more memory than the machine has."""


def memory_limit() -> int:
    """Bytes of physical memory of this machine (the bound for :func:`check_memory`)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):  # no sysconf: assume a generous 64 GiB
        return 64 << 30


def _gib(nbytes: float) -> str:
    return f"{nbytes / 2**30:.3g} GiB"


def check_memory(nbytes: float, what: str, change: str) -> None:
    """Raise MemoryBoundError when ``what`` needs more than the machine's memory; the
    message says how much and what to ``change``."""
    limit = memory_limit()
    if not nbytes <= limit:  # also catches NaN and inf estimates
        need = f"about {_gib(nbytes)}" if nbytes < 2**70 else "an unbounded amount"
        raise MemoryBoundError(
            f"{what} needs {need} of memory, more than this machine's {_gib(limit)}; {change}"
        )
