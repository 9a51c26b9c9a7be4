"""Checks of values read from configuration files (TOML tables): typed numbers with ranges
and allowed keys, each failing with one line ``WHERE: KEY = VALUE must be ...``."""

from __future__ import annotations

import math
from collections.abc import Iterable

from slicejax.errors import ConfigError

__all__ = ["number", "unknown_keys"]


def _bound(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def number(where: str, key: str, v, *, lo=None, hi=None, lo_open: bool = False, integer: bool = False,
           error: type[Exception] = ConfigError) -> float | int:
    """``v`` as a float (an int with ``integer``), checked finite and in ``[lo, hi]`` (``(lo, hi]``
    with ``lo_open``); a bool is not a number.

    Raises:
        error: ``WHERE: KEY = V must be ...`` naming the range.
    """
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise error(f"{where}: {key} = {v!r} must be a finite number")
    if integer and not float(v).is_integer():
        raise error(f"{where}: {key} = {v!r} must be an integer")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise error(f"{where}: {key} = {v!r} must be {'>' if lo_open else '>='} {_bound(lo)}")
    if hi is not None and v > hi:
        raise error(f"{where}: {key} = {v!r} must be <= {_bound(hi)}")
    return int(v) if integer else float(v)


def unknown_keys(where: str, got: Iterable[str], allowed: Iterable[str],
                 error: type[Exception] = ConfigError) -> None:
    """Raise ``error`` naming the first key of ``got`` (sorted) that is not ``allowed``."""
    allowed = list(allowed)
    bad = sorted(set(got) - set(allowed))
    if bad:
        raise error(f"{where}: unknown key {bad[0]!r}; allowed: {', '.join(allowed)}")
