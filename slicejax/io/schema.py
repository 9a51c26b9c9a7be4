"""Checks of values read from configuration files (TOML tables: materials, device profiles):
the file read as one table, typed numbers with ranges, required strings and allowed keys,
each failing with one line ``WHERE: KEY = VALUE must be ...``."""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterable
from pathlib import Path

from slicejax.errors import ConfigError
from slicejax.io.files import not_utf8

__all__ = ["read_toml", "number", "in_interval", "text", "unknown_keys"]


def _bound(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def read_toml(path, expected: str, error: type[Exception] = ConfigError) -> dict:
    """The table of a TOML file.

    Raises:
        error: ``PATH: ...`` for a folder (``expected`` says what the file should be), a file
            that cannot be read, bytes that are not UTF-8, or invalid TOML.
    """
    path = Path(path)
    if path.is_dir():
        raise error(f"{path}: is a directory, expected {expected}")
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except OSError as e:
        raise error(f"{path}: cannot read: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{path}: invalid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise error(not_utf8(path, e)) from None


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


def in_interval(where: str, key: str, v, interval, what: str = "a number",
                error: type[Exception] = ConfigError) -> float:
    """``v`` as a float inside ``interval`` (a :class:`slicejax.models.Interval`, which prints
    as the range); a bool is not a number.

    Raises:
        error: ``WHERE: KEY = V must be WHAT in RANGE`` or ``WHERE: KEY = V is out of range RANGE``.
    """
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise error(f"{where}: {key} = {v!r} must be {what} in {interval}")
    if not interval.contains(v):
        raise error(f"{where}: {key} = {v!r} is out of range {interval}")
    return float(v)


def text(where: str, table: dict, key: str, what: str, error: type[Exception] = ConfigError) -> str:
    """The required string ``table[key]``, stripped.

    Raises:
        error: ``WHERE: missing key KEY (WHAT)`` or ``WHERE: KEY = V must be WHAT`` (not a
            string, or only blanks).
    """
    if key not in table:
        raise error(f"{where}: missing key {key} ({what})")
    v = table[key]
    if not isinstance(v, str) or not v.strip():
        raise error(f"{where}: {key} = {v!r} must be {what}")
    return v.strip()


def unknown_keys(where: str, got: Iterable[str], allowed: Iterable[str],
                 error: type[Exception] = ConfigError) -> None:
    """Raise ``error`` naming the first key of ``got`` (sorted) that is not ``allowed``, in the
    words of the model parameters' check (:func:`slicejax.models.normalize_params`)."""
    allowed = list(allowed)
    bad = sorted(set(got) - set(allowed))
    if bad:
        raise error(f"{where}: unknown key {bad[0]} (allowed keys: {', '.join(allowed)})")
