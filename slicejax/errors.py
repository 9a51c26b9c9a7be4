"""The errors slicejax raises on purpose, under one root, and the memory bound that sizes are
checked against before anything is allocated.

``SlicejaxError`` is the root. Its children say whose fault it is: ``InputError`` (a value,
option or file the caller gave; the CLIs print it as one line and exit 2) with
``UsageError`` (how a command was called), ``ConfigError`` (a configuration file: material,
study or comparison config, device profile, placement table), ``FormatError`` (a data file
not in its format) and ``BudgetError`` (a size the algorithm or the machine cannot meet);
and ``DeviceError`` (the device failed, not the input). Library messages name values and
files, never command-line options: the CLI adds the option when it catches.
"""

from __future__ import annotations

import os

__all__ = ["SlicejaxError", "InputError", "UsageError", "ConfigError", "FormatError", "BudgetError",
           "DeviceError", "Advised", "OneLineError", "MemoryBoundError", "memory_limit", "check_memory"]


class SlicejaxError(Exception):
    """The root of every error slicejax raises on purpose."""


class InputError(SlicejaxError, ValueError):
    """Bad input: a value, option or file the caller gave (the CLIs: one line, exit status 2)."""


class UsageError(InputError):
    """A command called with options that are missing, conflict or are out of range."""


class ConfigError(InputError):
    """A configuration file (material, study or comparison config, device profile, placement
    table) is unreadable or invalid."""


class FormatError(InputError):
    """A data file (run, dense BRDF, fit, measured material) is unreadable or not in its format."""


class BudgetError(InputError):
    """A budget or size that cannot be met: the sample budget n by this placement, or memory."""


class DeviceError(SlicejaxError):
    """A device failure the runner may retry (after reopening the device)."""


class Advised:
    """Mixin of an error whose message ends in advice that its caller may word otherwise (the
    CLI names its options): ``advice`` is the key of that advice, ``facts`` the values its
    wording needs, ``where`` a prefix callers added (:meth:`within`)."""

    def __init__(self, message: str, advice: str | None = None, **facts):
        super().__init__(message)
        self.advice, self.facts = advice, facts

    def within(self, prefix: str):
        """The same error with ``prefix`` before its message (and its ``where`` fact)."""
        facts = {**self.facts, "where": prefix + self.facts.get("where", "")}
        return type(self)(prefix + str(self), self.advice, **facts)


class OneLineError(InputError):
    """Bad input whose message is one line, whatever a wrapped parser message looked like:
    the CLIs print it as a single error line (exit status 2)."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


class MemoryBoundError(BudgetError, OneLineError):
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
