"""Placement tables: which (e_s, a_s) to use for a budget n (the paper's Table 1 or the
placement study's own). Formats: TOML with ``rows = [{n_max, e_s, a_s}, ...]`` (see
slicejax/data/placement/paper_table1.toml) or CSV with header ``n_max,e_s,a_s`` (the study
writes studies/placement-quick/table1.csv; the package ships a copy, see :mod:`slicejax.data`);
``n_max = inf`` marks an open last row. A table whose last row is closed (a study that did
not reach the largest budgets) defers larger budgets to the paper's Table 1.

A row may name a non-uniform placement: an ``elevations`` column (a TOML list, or in a CSV
cell the numbers separated by spaces, "0 8 18 30 44 60 80"; e_s may then be left empty) and
optionally ``phi_0`` (the rotation of the azimuthal lattice); :func:`table_placement` gives
the :class:`~slicejax.slices.Placement` of a budget with them, its theta_max the row's last
elevation."""

from __future__ import annotations

import csv
from pathlib import Path

from slicejax import data
from slicejax.errors import ConfigError
from slicejax.io.files import not_utf8
from slicejax.io.schema import read_toml

__all__ = ["TableError", "default_table_path", "load_table", "load_rows", "placement_for", "table_placement"]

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


def _empty(v) -> bool:
    return v is None or (isinstance(v, str) and not v.strip())


def load_rows(path=None) -> list[dict]:
    """Rows ``{n_max, e_s, a_s, elevations, phi_0}``, n_max ascending; ``elevations`` is None
    for a uniform row (then e_s is its step; else e_s is the largest elevation interval)."""
    from slicejax.io.placement_file import PlacementFileError, parse_elevations

    path = Path(path) if path else default_table_path()
    if path.is_dir():
        raise TableError(f"{path}: is a directory, expected a placement table (CSV or TOML)")
    if not path.is_file():
        raise TableError(f"{path}: no such file")
    if path.suffix == ".toml":
        doc = read_toml(path, "a placement table (CSV or TOML)", TableError)
        if "rows" not in doc:
            raise TableError(f"{path}: not a placement table (no rows = [...])")
        rows = doc["rows"]
    else:
        try:
            with open(path, newline="", encoding="utf-8") as f:
                rows = [r for r in csv.DictReader(f)]
        except UnicodeDecodeError as e:
            raise TableError(not_utf8(path, e)) from None
        except csv.Error as e:
            raise TableError(f"{path}: not a placement table ({e.__class__.__name__}: {e})") from None
        except OSError as e:
            raise TableError(f"{path}: cannot read ({e.strerror or e})") from None
    if not isinstance(rows, list):
        raise TableError(f"{path}: rows = {rows!r:.60} must be a list of tables {{n_max, e_s, a_s}}")
    out = []
    for i, r in enumerate(rows):
        if not isinstance(r, dict):
            raise TableError(f"{path}: row {i + 1} = {r!r:.60} must be a table {{n_max, e_s, a_s}}")
        elev = None if _empty(r.get("elevations")) else r["elevations"]
        need = ("n_max", "a_s") if elev is not None else ("n_max", "e_s", "a_s")
        missing = [k for k in need if k not in r or _empty(r[k])]
        if missing:
            raise TableError(f"{path}: row {i + 1}: missing {', '.join(missing)}")
        row = {"n_max": _num(path, i, "n_max", r["n_max"]), "a_s": _num(path, i, "a_s", r["a_s"]),
               "elevations": None, "phi_0": 0.0}
        if elev is not None:
            try:
                row["elevations"] = parse_elevations(elev, f"{path}: row {i + 1}")
            except PlacementFileError as e:
                raise TableError(str(e)) from None
            d = [b - a for a, b in zip(row["elevations"], row["elevations"][1:])]
            row["e_s"] = max(d) if d else 0.0
        else:
            row["e_s"] = _num(path, i, "e_s", r["e_s"])
        if not _empty(r.get("phi_0")):
            try:
                row["phi_0"] = float(r["phi_0"])
            except (TypeError, ValueError):
                raise TableError(f"{path}: row {i + 1}: phi_0 = {r['phi_0']!r} is not a number") from None
        out.append(row)
    if not out:
        raise TableError(f"{path}: no rows")
    if any(b["n_max"] <= a["n_max"] for a, b in zip(out, out[1:])):
        raise TableError(f"{path}: n_max must increase from row to row")
    return out


def load_table(path=None) -> list[tuple[float, float, float]]:
    """Rows (n_max, e_s, a_s), n_max ascending (e_s: the largest elevation interval of a
    row with explicit elevations)."""
    return [(r["n_max"], r["e_s"], r["a_s"]) for r in load_rows(path)]


def _row_for(n: int, path=None) -> tuple[dict, str]:
    p = Path(path) if path else default_table_path()
    for r in load_rows(p):
        if n <= r["n_max"]:
            return r, str(p)
    if p != PAPER_TABLE:
        return _row_for(n, PAPER_TABLE)
    raise TableError(f"{p}: no row covers n = {n} (its last row must have n_max = inf)")


def placement_for(n: int, path=None) -> tuple[float, float, str]:
    """(e_s, a_s, table path) for budget n; a row naming explicit elevations or a phi_0 is
    refused (:func:`table_placement` gives its placement)."""
    r, p = _row_for(n, path)
    if r["elevations"] is not None or r["phi_0"]:
        raise TableError(f"{p}: the row for n = {n} names a non-uniform placement (elevations, phi_0); "
                         f"this use takes uniform (e_s, a_s) rows only")
    return r["e_s"], r["a_s"], p


def table_placement(n: int, path=None, theta_max: float = 80.0, min_step: float = 0.5, hv: bool = True):
    """(:class:`~slicejax.slices.Placement`, table path) for budget n, uniform or not:
    ``theta_max`` is a uniform row's; a row with elevations ends at its own theta_max, its
    last elevation."""
    from slicejax.slices import Placement, PlacementError

    r, p = _row_for(n, path)
    try:
        if r["elevations"] is None:
            pl = Placement(e_s=r["e_s"], a_s=r["a_s"], theta_max=theta_max, min_step=min_step, hv=hv,
                           phi_0=r["phi_0"])
        else:
            # the row's last elevation is its theta_max (an optimised placement may end below 80)
            pl = Placement.from_elevations(r["elevations"], r["a_s"], r["phi_0"], None, min_step, hv)
    except PlacementError as e:
        raise TableError(f"{p}: the row for n = {n}: {e}") from None
    return pl, p
