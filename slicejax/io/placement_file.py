"""Placement files: one slice placement, uniform or not, as TOML or JSON
(``slicejax simulate|plan|slices --placement FILE``)::

    elevations = [0, 8, 18, 30, 44, 60, 80]   # or e_s = 16 (uniform)
    a_s = 36
    phi_0 = 0          # rotation of the azimuthal lattice, [0, a_s/2); default 0
    theta_max = 80     # default: the last elevation (80 with e_s)
    min_step = 0.5     # default 0.5
    hv = true          # default true

Every problem is refused in one line naming the file (:class:`PlacementFileError`).
"""

from __future__ import annotations

import json
from pathlib import Path

from slicejax.errors import ConfigError
from slicejax.io.files import not_utf8
from slicejax.io.schema import read_toml
from slicejax.slices import Placement, PlacementError

__all__ = ["PlacementFileError", "load_placement", "placement_from_dict", "parse_elevations", "KEYS"]

KEYS = ("elevations", "e_s", "a_s", "phi_0", "theta_max", "min_step", "hv")


class PlacementFileError(ConfigError):
    """A placement file is unreadable or invalid."""


def parse_elevations(v, where: str) -> tuple[float, ...]:
    """Elevations from a list of numbers or a string of numbers separated by spaces or commas
    (the form of a CSV cell: "0 8 18 30 44 60 80")."""
    if isinstance(v, str):
        parts = v.replace(",", " ").split()
        try:
            return tuple(float(x) for x in parts)
        except ValueError:
            raise PlacementFileError(f"{where}: elevations = {v!r:.60} is not a list of degrees") from None
    if not isinstance(v, (list, tuple)):
        raise PlacementFileError(f"{where}: elevations = {v!r:.60} must be a list of degrees")
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise PlacementFileError(f"{where}: elevation {x!r:.30} is not a number of degrees")
    return tuple(float(x) for x in v)


def _number(where: str, key: str, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise PlacementFileError(f"{where}: {key} = {v!r:.40} is not a number")
    return float(v)  # as the CLI's options give them: a file and --e-s/--a-s name the same placement


def placement_from_dict(d: dict, where: str, hv: bool | None = None) -> Placement:
    """The :class:`Placement` of a placement table (the file's content); ``hv`` overrides
    the table's."""
    if not isinstance(d, dict):
        raise PlacementFileError(f"{where}: expected a table of {', '.join(KEYS)}")
    unknown = sorted(set(d) - set(KEYS))
    if unknown:
        raise PlacementFileError(f"{where}: unknown key(s) {', '.join(unknown)}; expected {', '.join(KEYS)}")
    if "a_s" not in d:
        raise PlacementFileError(f"{where}: a_s (the azimuthal step, degrees) is missing")
    if ("elevations" in d) == ("e_s" in d):
        raise PlacementFileError(f"{where}: give elevations = [0, ..., theta_max] or e_s (uniform), one of them")
    hv_ = d.get("hv", True)
    if not isinstance(hv_, bool):
        raise PlacementFileError(f"{where}: hv = {hv_!r:.20} must be true or false")
    kw = {k: _number(where, k, d[k]) for k in ("a_s", "phi_0", "theta_max", "min_step", "e_s") if k in d}
    kw["hv"] = hv_ if hv is None else hv
    try:
        if "elevations" in d:
            elev = parse_elevations(d["elevations"], where)
            kw.pop("e_s", None)
            return Placement.from_elevations(elev, **kw)
        return Placement(**kw)
    except PlacementError as e:
        raise PlacementFileError(f"{where}: {e}") from None


def load_placement(path) -> Placement:
    """The placement of a TOML (``.toml``) or JSON file."""
    p = Path(path)
    if p.is_dir():
        raise PlacementFileError(f"{path}: is a directory, expected a placement file (TOML or JSON)")
    if not p.is_file():
        raise PlacementFileError(f"{path}: no such file")
    if p.suffix.lower() != ".json":
        return placement_from_dict(read_toml(p, "a placement file (TOML or JSON)", PlacementFileError), str(path))
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise PlacementFileError(not_utf8(path, e)) from None
    except json.JSONDecodeError as e:
        raise PlacementFileError(f"{path}: not a JSON placement file ({str(e).splitlines()[0]})") from None
    except OSError as e:
        raise PlacementFileError(f"{path}: cannot read ({e.strerror or e})") from None
    return placement_from_dict(d, str(path))
