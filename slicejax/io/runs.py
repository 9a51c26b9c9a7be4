"""Measurement tables (RUN.h5) and dense BRDFs (BRDF.h5). Layouts (docs/formats.md):

RUN.h5
    /samples/directions  float64 (N, 4)  theta_i, phi_i, theta_v, phi_v in degrees
    /samples/values      float64 (N, 3)  RGB, 1/sr
    /samples/step        int32   (N,)    algorithm batch that chose the sample (0 = intersections)
    attributes: format = "slicejax-run", format_version, slicejax_version, placement (JSON:
    e_s, a_s, theta_max, min_step, hv), algorithm (JSON: n, k, p1, p2), source, plus
    whatever the writer adds (JSON strings). Datasets are resizable along N so a journal can
    append and flush batch by batch.

BRDF.h5
    /brdf  float32 [41, 41, 180, 180, 3] (theta_i, theta_v, phi_i, phi_v, channel), chunked
           per (theta_i, theta_v) subspace, gzip level 1 with shuffle
    /axes/theta, /axes/phi  float64, degrees
    attributes: format = "slicejax-brdf", format_version, slicejax_version, units = "1/sr",
    axes = "theta_i,theta_v,phi_i,phi_v,channel", plus provenance (JSON strings).

Every file is written to a temporary name in the same folder and renamed into place.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

import slicejax
from slicejax.errors import FormatError
from slicejax.grid import Grid
from slicejax.io.files import atomic_path

__all__ = ["RunFormatError", "Run", "write_run", "read_run", "write_brdf", "read_brdf", "decode_attrs", "open_format",
           "run_placement", "brdf_grid"]

RUN_FORMAT = "slicejax-run"
BRDF_FORMAT = "slicejax-brdf"
FORMAT_VERSION = 1


class RunFormatError(FormatError):
    """A file is not a readable slicejax run or BRDF file."""


@dataclass
class Run:
    directions: np.ndarray
    values: np.ndarray
    step: np.ndarray
    attrs: dict
    placement: object = None  # the validated slicejax.slices.Placement of attrs["placement"]


def _attrs_out(f, attrs: dict):
    for k, v in attrs.items():
        f.attrs[k] = v if isinstance(v, (str, int, float, np.integer, np.floating)) else json.dumps(v)


def decode_attrs(attrs) -> dict:
    """HDF5 attributes as Python values: bytes decoded, JSON strings parsed, NumPy scalars
    unwrapped (the inverse of how slicejax writes them)."""
    out = {}
    for k, v in attrs.items():
        if isinstance(v, bytes):
            v = v.decode()
        if isinstance(v, str) and v[:1] in "{[":
            try:
                v = json.loads(v)
            except json.JSONDecodeError:
                pass
        out[k] = v.item() if isinstance(v, np.generic) else v
    return out


def write_run(path, directions, values, step, attrs: dict) -> Path:
    """Write a complete measurement table atomically."""
    d = np.asarray(directions, np.float64).reshape(-1, 4)
    v = np.asarray(values, np.float64).reshape(-1, 3)
    s = np.asarray(step, np.int32).reshape(-1)
    if not len(d) == len(v) == len(s):
        raise ValueError("directions, values and step must have the same length")
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            g = f.create_group("samples")
            chunk = max(1, min(len(d), 4096))
            g.create_dataset("directions", data=d, maxshape=(None, 4), chunks=(chunk, 4))
            g.create_dataset("values", data=v, maxshape=(None, 3), chunks=(chunk, 3))
            g.create_dataset("step", data=s, maxshape=(None,), chunks=(chunk,))
            _attrs_out(f, {"format": RUN_FORMAT, "format_version": FORMAT_VERSION,
                           "slicejax_version": slicejax.__version__, **attrs})
    return Path(path)


def open_format(path, fmt: str, version: int = FORMAT_VERSION, error: type[Exception] = RunFormatError):
    """Open a slicejax HDF5 file for reading after checking its ``format`` and
    ``format_version`` attributes; ``error`` (one line naming the file) when it is missing,
    not HDF5, or another format or version."""
    p = Path(path)
    if p.is_dir():
        raise error(f"{path}: is a directory, expected a {fmt} file")
    if not p.is_file():
        raise error(f"{path}: no such file")
    try:
        f = h5py.File(p, "r")
    except OSError as e:
        raise error(f"{path}: not an HDF5 file ({e.__class__.__name__})") from None
    try:
        got = f.attrs.get("format")
        ver = f.attrs.get("format_version", -1)
    except OSError as e:  # a damaged attribute table
        f.close()
        raise error(f"{path}: unreadable attributes ({e.__class__.__name__})") from None
    got = got.decode() if isinstance(got, bytes) else got
    if got != fmt:
        f.close()
        raise error(f"{path}: format attribute is {got!r}, expected {fmt!r}")
    if isinstance(ver, (bool, np.bool_)) or not isinstance(ver, (int, np.integer)):
        f.close()
        raise error(f"{path}: format_version attribute is {ver!r}, expected the integer {version}")
    ver = int(ver)
    if ver != version:
        f.close()
        raise error(f"{path}: format_version {ver}, this slicejax reads {version}")
    return f


def _first_bad(path, name: str, a: np.ndarray, negative: bool) -> None:
    """RunFormatError naming the first NaN / inf / beyond-float32 (or, with ``negative``,
    negative) entry: the reconstruction computes in float32."""
    bad = ~np.isfinite(a) | (np.abs(a) > np.finfo(np.float32).max)
    if negative:
        bad |= a < 0
    if bad.any():
        idx = tuple(int(i) for i in np.unravel_index(int(np.flatnonzero(bad)[0]), a.shape))
        what = "non-finite, beyond float32 or negative" if negative else "non-finite or beyond float32"
        raise RunFormatError(f"{path}: {name}{list(idx)} = {float(a[idx])!r} is {what} "
                             f"({int(bad.sum())} such entries)")


def _dataset(path, f, name: str) -> np.ndarray:
    """A numeric dataset read whole; RunFormatError when missing, not a dataset, not
    numbers, or unreadable (a truncated file)."""
    try:
        ds = f[name]
    except KeyError:
        raise RunFormatError(f"{path}: missing dataset /{name}") from None
    if not isinstance(ds, h5py.Dataset):
        raise RunFormatError(f"{path}: /{name} is not a dataset")
    if ds.dtype.kind not in "iuf":
        raise RunFormatError(f"{path}: /{name} has dtype {ds.dtype}, expected numbers")
    try:
        return ds[...]
    except (OSError, ValueError) as e:
        raise RunFormatError(f"{path}: /{name} is unreadable ({e.__class__.__name__}: "
                             f"{' '.join(str(e).split())[:80]})") from None


def _decoded(path, f) -> dict:
    try:
        return decode_attrs(f.attrs)
    except (OSError, UnicodeDecodeError) as e:
        raise RunFormatError(f"{path}: unreadable attributes ({e.__class__.__name__})") from None


def _json_attr(path, attrs: dict, name: str) -> dict:
    """A JSON-object attribute; RunFormatError naming file and attribute otherwise."""
    if name not in attrs:
        raise RunFormatError(f"{path}: no {name} attribute")
    v = attrs[name]
    if isinstance(v, str):
        try:
            v = json.loads(v)
        except json.JSONDecodeError as e:
            raise RunFormatError(f"{path}: {name} attribute is not valid JSON ({e.msg}, "
                                 f"column {e.colno})") from None
    if not isinstance(v, dict):
        raise RunFormatError(f"{path}: {name} attribute is {v!r}, expected a JSON object")
    return v


def run_placement(path, attrs: dict):
    """The :class:`~slicejax.slices.Placement` of a run's ``placement`` attribute;
    RunFormatError naming file and attribute when it is missing or invalid."""
    from slicejax.slices import Placement

    pl = _json_attr(path, attrs, "placement")
    try:
        return Placement(**pl)
    except (TypeError, ValueError) as e:
        raise RunFormatError(f"{path}: placement attribute {json.dumps(pl)[:120]} is invalid "
                             f"({' '.join(str(e).split())})") from None


def read_run(path) -> Run:
    """A measurement table, validated: shapes, finite directions, finite non-negative
    values and a valid placement attribute (RunFormatError naming the file otherwise)."""
    with open_format(path, RUN_FORMAT) as f:
        d = _dataset(path, f, "samples/directions")
        v = _dataset(path, f, "samples/values")
        s = _dataset(path, f, "samples/step")
        attrs = _decoded(path, f)
    if d.ndim != 2 or d.shape[1] != 4 or v.shape != (len(d), 3) or s.shape != (len(d),):
        raise RunFormatError(
            f"{path}: /samples shapes {d.shape}, {v.shape}, {s.shape}; expected (N,4), (N,3), (N,)"
        )
    if len(d) == 0:
        raise RunFormatError(f"{path}: /samples is empty: no sample to read")
    _first_bad(path, "/samples/directions", d, negative=False)
    _first_bad(path, "/samples/values", v, negative=True)
    if np.any(s < 0):
        i = int(np.flatnonzero(s < 0)[0])
        raise RunFormatError(f"{path}: /samples/step[{i}] = {int(s[i])} is negative (batches count from 0)")
    placement = run_placement(path, attrs)
    return Run(d, v, s, attrs, placement)


def write_brdf(path, brdf: np.ndarray, grid: Grid, attrs: dict) -> Path:
    """Write a dense BRDF atomically."""
    if brdf.shape != grid.shape:
        raise ValueError(f"brdf shape {brdf.shape} does not match the grid {grid.shape}")
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.create_dataset(
                "brdf", data=np.asarray(brdf, np.float32), chunks=(1, 1) + grid.shape[2:],
                compression="gzip", compression_opts=1, shuffle=True,
            )
            f.create_dataset("axes/theta", data=grid.theta)
            f.create_dataset("axes/phi", data=grid.phi)
            _attrs_out(f, {"format": BRDF_FORMAT, "format_version": FORMAT_VERSION,
                           "slicejax_version": slicejax.__version__, "units": "1/sr",
                           "axes": "theta_i,theta_v,phi_i,phi_v,channel",
                           "grid": grid.to_dict(), **attrs})
    return Path(path)


def _brdf_grid(path, f, attrs: dict) -> Grid:
    g = _json_attr(path, attrs, "grid")
    try:
        grid = Grid(**g)
    except (TypeError, ValueError) as e:
        raise RunFormatError(f"{path}: grid attribute {json.dumps(g)[:120]} is invalid "
                             f"({' '.join(str(e).split())})") from None
    ds = f.get("brdf")
    if not isinstance(ds, h5py.Dataset):
        raise RunFormatError(f"{path}: missing dataset /brdf")
    if tuple(ds.shape) != grid.shape:
        raise RunFormatError(f"{path}: /brdf has shape {tuple(ds.shape)}, its grid attribute says {grid.shape}")
    return grid


def brdf_grid(path) -> Grid:
    """The validated grid of a BRDF.h5 (attributes and the shape of /brdf; no data read)."""
    with open_format(path, BRDF_FORMAT) as f:
        return _brdf_grid(path, f, _decoded(path, f))


def read_brdf(path) -> tuple[np.ndarray, Grid, dict]:
    """A dense BRDF, validated: format, grid attribute matching /brdf, finite non-negative
    values (RunFormatError naming the file and the first bad entry otherwise)."""
    with open_format(path, BRDF_FORMAT) as f:
        attrs = _decoded(path, f)
        grid = _brdf_grid(path, f, attrs)
        data = _dataset(path, f, "brdf")
    _first_bad(path, "/brdf", data, negative=True)
    return data, grid, attrs
