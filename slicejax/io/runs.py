"""Measurement tables (RUN.h5) and dense BRDFs (BRDF.h5). Layouts (design.md, "Files"):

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
import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

import slicejax
from slicejax.grid import Grid
from slicejax.io.files import temp_beside

__all__ = ["RunFormatError", "Run", "write_run", "read_run", "write_brdf", "read_brdf", "decode_attrs", "open_format"]

RUN_FORMAT = "slicejax-run"
BRDF_FORMAT = "slicejax-brdf"
FORMAT_VERSION = 1


class RunFormatError(ValueError):
    """A file is not a readable slicejax run or BRDF file."""


@dataclass
class Run:
    directions: np.ndarray
    values: np.ndarray
    step: np.ndarray
    attrs: dict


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
    path, tmp = temp_beside(path)
    d = np.asarray(directions, np.float64).reshape(-1, 4)
    v = np.asarray(values, np.float64).reshape(-1, 3)
    s = np.asarray(step, np.int32).reshape(-1)
    if not len(d) == len(v) == len(s):
        raise ValueError("directions, values and step must have the same length")
    with h5py.File(tmp, "w") as f:
        g = f.create_group("samples")
        chunk = max(1, min(len(d), 4096))
        g.create_dataset("directions", data=d, maxshape=(None, 4), chunks=(chunk, 4))
        g.create_dataset("values", data=v, maxshape=(None, 3), chunks=(chunk, 3))
        g.create_dataset("step", data=s, maxshape=(None,), chunks=(chunk,))
        _attrs_out(f, {"format": RUN_FORMAT, "format_version": FORMAT_VERSION,
                       "slicejax_version": slicejax.__version__, **attrs})
    os.replace(tmp, path)
    return path


def open_format(path, fmt: str, version: int = FORMAT_VERSION, error: type[Exception] = RunFormatError):
    """Open a slicejax HDF5 file for reading after checking its ``format`` and
    ``format_version`` attributes; ``error`` (one line naming the file) when it is missing,
    not HDF5, or another format or version."""
    p = Path(path)
    if not p.is_file():
        raise error(f"{path}: no such file")
    try:
        f = h5py.File(p, "r")
    except OSError as e:
        raise error(f"{path}: not an HDF5 file ({e.__class__.__name__})") from None
    got = f.attrs.get("format")
    got = got.decode() if isinstance(got, bytes) else got
    if got != fmt:
        f.close()
        raise error(f"{path}: format attribute is {got!r}, expected {fmt!r}")
    ver = int(f.attrs.get("format_version", -1))
    if ver != version:
        f.close()
        raise error(f"{path}: format_version {ver}, this slicejax reads {version}")
    return f


def read_run(path) -> Run:
    with open_format(path, RUN_FORMAT) as f:
        try:
            g = f["samples"]
            d, v, s = g["directions"][...], g["values"][...], g["step"][...]
        except KeyError as e:
            raise RunFormatError(f"{path}: missing dataset {e}") from None
        attrs = decode_attrs(f.attrs)
    if d.ndim != 2 or d.shape[1] != 4 or v.shape != (len(d), 3) or s.shape != (len(d),):
        raise RunFormatError(
            f"{path}: /samples shapes {d.shape}, {v.shape}, {s.shape}; expected (N,4), (N,3), (N,)"
        )
    if "placement" not in attrs:
        raise RunFormatError(f"{path}: no placement attribute")
    return Run(d, v, s, attrs)


def write_brdf(path, brdf: np.ndarray, grid: Grid, attrs: dict) -> Path:
    """Write a dense BRDF atomically."""
    path, tmp = temp_beside(path)
    if brdf.shape != grid.shape:
        raise ValueError(f"brdf shape {brdf.shape} does not match the grid {grid.shape}")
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
    os.replace(tmp, path)
    return path


def read_brdf(path) -> tuple[np.ndarray, Grid, dict]:
    with open_format(path, BRDF_FORMAT) as f:
        data = f["brdf"][...]
        attrs = decode_attrs(f.attrs)
    g = attrs.get("grid", {})
    grid = Grid(**g) if isinstance(g, dict) else Grid()
    return data, grid, attrs
