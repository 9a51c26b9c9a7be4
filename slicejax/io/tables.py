"""Placement tables: which (e_s, a_s) to use for a budget n (the paper's Table 1 or the
placement study's own). Formats: TOML with ``rows = [{n_max, e_s, a_s}, ...]`` (see
slicejax/data/placement/paper_table1.toml) or CSV with header ``n_max,e_s,a_s`` (the study
writes studies/placement-quick/table1.csv; the package ships a copy, see :mod:`slicejax.data`);
``n_max = inf`` marks an open last row. A table whose last row is closed (a study that did
not reach the largest budgets) defers larger budgets to the paper's Table 1."""

from __future__ import annotations

import csv
import tomllib
from pathlib import Path

from slicejax import data
from slicejax.errors import ConfigError
from slicejax.io.files import not_utf8

__all__ = ["TableError", "default_table_path", "load_table", "placement_for"]

PAPER_TABLE = data.path("placement", "paper_table1.toml")
STUDY_TABLE = data.path("placement", "table1.csv")  # the quick placement study's, as shipped


class TableError(ConfigError):
    """A placement table is unreadable or invalid."""


def default_table_path() -> Path:
    """The placement study's table when it is shipped, else the paper's Table 1."""
    return STUDY_TABLE if STUDY_TABLE.is_file() else PAPER_TABLE


def _num(path, i, key, v) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise TableError(f"{path}: row {i + 1}: {key} = {v!r} is not a number") from None
    if not x > 0 or (key != "n_max" and not x < float("inf")):
        raise TableError(f"{path}: row {i + 1}: {key} = {v!r} must be > 0")
    return x


def load_table(path=None) -> list[tuple[float, float, float]]:
    """Rows (n_max, e_s, a_s), n_max ascending."""
    path = Path(path) if path else default_table_path()
    if path.is_dir():
        raise TableError(f"{path}: is a directory, expected a placement table (CSV or TOML)")
    if not path.is_file():
        raise TableError(f"{path}: no such file")
    try:
        if path.suffix == ".toml":
            rows = tomllib.loads(path.read_text(encoding="utf-8"))["rows"]
        else:
            with open(path, newline="", encoding="utf-8") as f:
                rows = [r for r in csv.DictReader(f)]
    except UnicodeDecodeError as e:
        raise TableError(not_utf8(path, e)) from None
    except (tomllib.TOMLDecodeError, KeyError, csv.Error) as e:
        raise TableError(f"{path}: not a placement table ({e.__class__.__name__}: {e})") from None
    except OSError as e:
        raise TableError(f"{path}: cannot read ({e.strerror or e})") from None
    if not isinstance(rows, list):
        raise TableError(f"{path}: rows = {rows!r:.60} must be a list of tables {{n_max, e_s, a_s}}")
    out = []
    for i, r in enumerate(rows):
        if not isinstance(r, dict):
            raise TableError(f"{path}: row {i + 1} = {r!r:.60} must be a table {{n_max, e_s, a_s}}")
        missing = [k for k in ("n_max", "e_s", "a_s") if k not in r]
        if missing:
            raise TableError(f"{path}: row {i + 1}: missing {', '.join(missing)}")
        out.append((_num(path, i, "n_max", r["n_max"]), _num(path, i, "e_s", r["e_s"]),
                    _num(path, i, "a_s", r["a_s"])))
    if not out:
        raise TableError(f"{path}: no rows")
    if any(b[0] <= a[0] for a, b in zip(out, out[1:])):
        raise TableError(f"{path}: n_max must increase from row to row")
    return out


def placement_for(n: int, path=None) -> tuple[float, float, str]:
    """(e_s, a_s, table path) for budget n."""
    p = Path(path) if path else default_table_path()
    for n_max, e_s, a_s in load_table(p):
        if n <= n_max:
            return e_s, a_s, str(p)
    if p != PAPER_TABLE:
        return placement_for(n, PAPER_TABLE)
    raise TableError(f"{p}: no row covers n = {n} (its last row must have n_max = inf)")
