"""Measurement tables (RUN.h5) and dense BRDFs (BRDF.h5). Layouts (docs/formats.md):

RUN.h5
    /samples/directions  float64 (N, 4)  theta_i, phi_i, theta_v, phi_v in degrees
    /samples/values      float64 (N, 3)  RGB, 1/sr
    /samples/step        int32   (N,)    algorithm batch that chose the sample (0 = intersections)
    /samples/sample, /samples/angle, /samples/channel  dimension scales (rows; column names)
    attributes: format = "slicejax-run", format_version, slicejax_version, conventions,
    placement (JSON: e_s, a_s, theta_max, min_step, hv), algorithm (JSON: n, k, p1, p2),
    source, command, plus whatever the writer adds (JSON strings). Datasets are resizable
    along N so a journal can append and flush batch by batch.

BRDF.h5
    /brdf  float32 [41, 41, 180, 180, 3] (theta_i, theta_v, phi_i, phi_v, channel), chunked
           per (theta_i, theta_v) subspace, uncompressed (studies/bench/io.md)
    /theta_i, /theta_v, /phi_i, /phi_v  float64, degrees; /channel  str: dimension scales
    /axes/theta, /axes/phi  float64, degrees (the layout before dimension scales)
    attributes: format = "slicejax-brdf", format_version, slicejax_version, units = "1/sr",
    axes = "theta_i,theta_v,phi_i,phi_v,channel", conventions, command, plus provenance.

Every dataset has a ``units`` attribute; ``conventions`` (JSON) states the frame, the light
and view roles, the value units and colour space and the theta range (docs/conventions.md).

Every file is written to a temporary name in the same folder and renamed into place.
"""

from __future__ import annotations

import hashlib
import json
import os
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

import slicejax
from slicejax.errors import FormatError
from slicejax.grid import Grid
from slicejax.io.files import atomic_path

__all__ = ["RunFormatError", "Run", "write_run", "read_run", "write_brdf", "read_brdf", "read_brdf_nodes",
           "decode_attrs", "open_format", "run_placement", "brdf_grid", "command_line", "conventions",
           "file_ref", "describe_samples"]

RUN_FORMAT = "slicejax-run"
BRDF_FORMAT = "slicejax-brdf"
FORMAT_VERSION = 1


ANGLES = ("theta_i", "phi_i", "theta_v", "phi_v")
CHANNELS = ("r", "g", "b")
BRDF_DIMS = ("theta_i", "theta_v", "phi_i", "phi_v", "channel")
NETCDF_DIM_ONLY = "This is a netCDF dimension but not a netCDF variable."
# per-sample timestamps of a journal (CF form, so netCDF tools decode them as dates)
TIME_UNITS = "seconds since 1970-01-01 00:00:00"


def command_line(argv: list[str] | None = None) -> str:
    """The full command line of this process, shell-quoted; the program is named ``slicejax``
    when it is the slicejax CLI (console script or ``python -m slicejax``)."""
    argv = list(sys.argv if argv is None else argv)
    if not argv:
        return ""
    prog = argv[0]
    if Path(prog).name == "slicejax" or Path(prog).parts[-2:] == ("slicejax", "__main__.py"):
        prog = "slicejax"
    return shlex.join([prog, *argv[1:]])


def conventions(theta_max: float | None) -> dict:
    """What a file's numbers mean (docs/conventions.md), for the ``conventions`` attribute."""
    return {
        "document": "slicejax docs/conventions.md",
        "roles": "index i = light (illumination) direction, index v = view direction; both point away "
                 "from the surface",
        "direction_pair": "[theta_i, phi_i, theta_v, phi_v], degrees",
        "theta": "polar angle from the surface normal n (local z), degrees",
        "phi": "azimuth from the tangent x (phi = 0; the anisotropy axis at orientation gamma = 0), "
               "counter-clockwise seen from above (+z), degrees in [0, 360); at theta = 0 phi is 0",
        "theta_range_deg": None if theta_max is None else [0.0, float(theta_max)],
        "values": "BRDF in 1/sr, without the cosine factor (neither cos theta_i nor cos theta_v)",
        "rgb": "linear RGB, sRGB / Rec. 709 primaries, D65 white, no transfer curve: the space of the "
               "RGL *_rgb.bsdf files and of Mitsuba's *_rgb variants; material parameters are "
               "per-channel in the same space",
    }


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_ref(path, out, sha256: str | None = None) -> dict:
    """A reference to an input file from an output file: its path relative to the output's
    folder and the sha256 of its bytes (``sha256`` when the caller has it already)."""
    p = Path(path)
    rel = os.path.relpath(os.path.abspath(p), os.path.abspath(Path(out).parent))
    return {"path": rel, "sha256": sha256 or (_sha256(p) if p.is_file() else "")}


def _scale(f, name: str, data, units: str | None, long_name: str):
    ds = f.create_dataset(name, data=data)
    if units is not None:
        ds.attrs["units"] = units
    ds.attrs["long_name"] = long_name
    ds.make_scale(Path(name).name)
    return ds


def _attach(ds, dims: tuple, scales: dict) -> None:
    for k, d in enumerate(dims):
        ds.dims[k].label = d
        if d in scales:
            ds.dims[k].attach_scale(scales[d])


def describe_samples(g, names=("directions", "values", "step")) -> None:
    """Units, dimension names and the column scales (angle, channel) of a RUN.h5's
    /samples datasets (write_run and the journal)."""
    n = g["step"].shape[0]
    # netCDF's form of a dimension without a coordinate variable; resized with the rows
    sample = g.create_dataset("sample", shape=(n,), maxshape=(None,), dtype=np.float32, chunks=(4096,))
    sample.make_scale(NETCDF_DIM_ONLY)
    scales = {"sample": sample,
              "angle": _scale(g, "angle", np.array(ANGLES, dtype=object), None,
                              "column of /samples/directions"),
              "channel": _scale(g, "channel", np.array(CHANNELS, dtype=object), None,
                                "RGB channel (linear sRGB primaries)")}
    for ds_name, dims, units, long in (
            ("directions", ("sample", "angle"), "degree", "measured direction pair [theta_i, phi_i, theta_v, phi_v]"),
            ("values", ("sample", "channel"), "1/sr", "BRDF value, RGB, without the cosine factor"),
            ("step", ("sample",), "1", "algorithm batch that requested the sample (0 = intersections)"),
            ("flag", ("sample",), "1", "0 good; 1 re-measured good; 2 invalid twice"),
            ("time", ("sample",), TIME_UNITS, "UTC time the sample was journaled (POSIX seconds)")):
        if ds_name in names:
            ds = g[ds_name]
            ds.attrs["units"] = units
            ds.attrs["long_name"] = long
            _attach(ds, dims, scales)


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
            describe_samples(g)
            pl = attrs.get("placement")
            theta_max = pl.get("theta_max") if isinstance(pl, dict) else None
            _attrs_out(f, {"format": RUN_FORMAT, "format_version": FORMAT_VERSION,
                           "slicejax_version": slicejax.__version__, "conventions": conventions(theta_max),
                           "command": command_line(), **attrs})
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


def _first_bad(path, name: str, a: np.ndarray, negative: bool, at: tuple = ()) -> None:
    """RunFormatError naming the first NaN / inf / beyond-float32 (or, with ``negative``,
    negative) entry: the reconstruction computes in float32. ``at``: the index of ``a``'s
    first entry in the dataset (``a`` a part of it)."""
    bad = ~np.isfinite(a) | (np.abs(a) > np.finfo(np.float32).max)
    if negative:
        bad |= a < 0
    if bad.any():
        idx = tuple(int(i) for i in np.unravel_index(int(np.flatnonzero(bad)[0]), a.shape))
        what = "non-finite, beyond float32 or negative" if negative else "non-finite or beyond float32"
        full = [*at, *idx]
        raise RunFormatError(f"{path}: {name}{full} = {float(a[idx])!r} is {what} "
                             f"({int(bad.sum())} such entries" + (" in the part read" if at else "") + ")")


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


# one chunk per (theta_i, theta_v) subspace (what a point lookup reads), uncompressed: every
# compressor costs more time than the reconstruction it stores (studies/bench/io.md)
BRDF_STORAGE = {"compression": None, "shuffle": False}


def write_brdf(path, brdf: np.ndarray, grid: Grid, attrs: dict, std: np.ndarray | None = None) -> Path:
    """Write a dense BRDF atomically, with dimension scales (netCDF-readable); ``std``, the
    reconstruction's propagated standard deviation on the same grid, goes to /std."""
    if brdf.shape != grid.shape:
        raise ValueError(f"brdf shape {brdf.shape} does not match the grid {grid.shape}")
    if std is not None and std.shape != grid.shape:
        raise ValueError(f"std shape {std.shape} does not match the grid {grid.shape}")
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            ds = f.create_dataset("brdf", data=np.asarray(brdf, np.float32), chunks=(1, 1) + grid.shape[2:],
                                  **BRDF_STORAGE)
            ds.attrs["units"] = "1/sr"
            ds.attrs["long_name"] = "BRDF value, RGB, without the cosine factor"
            scales = {}
            for name, axis in (("theta_i", grid.theta), ("theta_v", grid.theta),
                               ("phi_i", grid.phi), ("phi_v", grid.phi)):
                role = "light" if name.endswith("_i") else "view"
                kind = "polar angle from the normal" if name.startswith("theta") else "azimuth from the tangent"
                scales[name] = _scale(f, name, axis, "degree", f"{role} direction, {kind}")
            scales["channel"] = _scale(f, "channel", np.array(CHANNELS, dtype=object), None,
                                       "RGB channel (linear sRGB primaries)")
            _attach(ds, BRDF_DIMS, scales)
            if std is not None:  # readers of /brdf ignore it: older readers still read the file
                sd = f.create_dataset("std", data=np.asarray(std, np.float32), chunks=(1, 1) + grid.shape[2:],
                                      **BRDF_STORAGE)
                sd.attrs["units"] = "1/sr"
                sd.attrs["long_name"] = "standard deviation of the BRDF value under measurement noise, first order"
                _attach(sd, BRDF_DIMS, scales)
            for name, axis in (("axes/theta", grid.theta), ("axes/phi", grid.phi)):
                f.create_dataset(name, data=axis).attrs["units"] = "degree"
            _attrs_out(f, {"format": BRDF_FORMAT, "format_version": FORMAT_VERSION,
                           "slicejax_version": slicejax.__version__, "units": "1/sr",
                           "axes": ",".join(BRDF_DIMS), "grid": grid.to_dict(),
                           "conventions": conventions(grid.theta_max), "command": command_line(), **attrs})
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


def read_brdf_nodes(path, nodes) -> tuple[np.ndarray, dict, Grid, dict]:
    """The (theta_i, theta_v) subspaces of a dense BRDF that ``nodes`` name, read chunk by
    chunk (the whole table when they are most of it), validated like :func:`read_brdf` on
    what is read.

    Args:
        nodes: (K, 2) int grid indices (theta_i, theta_v), repeats allowed.

    Returns:
        (data (U, P, P, 3) float32, index {(i, j): row of data}, grid, attrs).
    """
    nodes = np.asarray(nodes, np.int64).reshape(-1, 2)
    uniq = sorted({(int(i), int(j)) for i, j in nodes})
    with open_format(path, BRDF_FORMAT) as f:
        attrs = _decoded(path, f)
        grid = _brdf_grid(path, f, attrs)
        G = len(grid.theta)
        if 4 * len(uniq) > G * G:
            whole = _dataset(path, f, "brdf")
            _first_bad(path, "/brdf", whole, negative=True)
            return whole.reshape((G * G,) + whole.shape[2:]), {(i, j): i * G + j for i in range(G)
                                                                for j in range(G)}, grid, attrs
        ds = f["brdf"]
        if ds.dtype.kind not in "iuf":
            raise RunFormatError(f"{path}: /brdf has dtype {ds.dtype}, expected numbers")
        data = np.empty((len(uniq),) + tuple(ds.shape[2:]), ds.dtype)
        for k, (i, j) in enumerate(uniq):
            try:
                data[k] = ds[i, j]
            except (OSError, ValueError) as e:
                raise RunFormatError(f"{path}: /brdf is unreadable ({e.__class__.__name__}: "
                                     f"{' '.join(str(e).split())[:80]})") from None
            _first_bad(path, "/brdf", data[k], negative=True, at=(i, j))
    return data, {ij: k for k, ij in enumerate(uniq)}, grid, attrs
