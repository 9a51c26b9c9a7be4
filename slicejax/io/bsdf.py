"""Reader for Mitsuba `tensor_file`s and the RGL `.bsdf` measured materials stored in them.

File layout (little-endian), as written by the RGL database and read by Mitsuba 3's
`TensorFile` and rgl-epfl `brdf-loader`:

    char[12] "tensor_file\\0"; u8 major = 1; u8 minor = 0; u32 n_fields;
    per field: u16 name_len; char[name_len] name; u16 ndim; u8 dtype; u64 offset;
               u64 shape[ndim]
    payload of each field at its absolute `offset`, C order.

dtype codes: 1 u8, 2 i8, 3 u16, 4 i16, 5 u32, 6 i32, 7 u64, 8 i64, 9 f16, 10 f32, 11 f64.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from slicejax.errors import FormatError
from slicejax.measured import RGLMeasured

__all__ = ["BSDFFormatError", "load_bsdf", "read_tensor_file"]

_MAGIC = b"tensor_file\x00"
_DTYPES = {
    1: np.dtype("<u1"),
    2: np.dtype("<i1"),
    3: np.dtype("<u2"),
    4: np.dtype("<i2"),
    5: np.dtype("<u4"),
    6: np.dtype("<i4"),
    7: np.dtype("<u8"),
    8: np.dtype("<i8"),
    9: np.dtype("<f2"),
    10: np.dtype("<f4"),
    11: np.dtype("<f8"),
}

# Field dtypes that Mitsuba's `measured` plugin insists on (RGB files).
_FIELD_DTYPES = {
    "theta_i": np.dtype(np.float32),
    "phi_i": np.dtype(np.float32),
    "ndf": np.dtype(np.float32),
    "sigma": np.dtype(np.float32),
    "vndf": np.dtype(np.float32),
    "rgb": np.dtype(np.float32),
    "jacobian": np.dtype(np.uint8),
}


class BSDFFormatError(FormatError):
    """A file is not a readable tensor_file / RGL `.bsdf` material; the message names the
    file and what was expected."""


def read_tensor_file(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read every field of a Mitsuba `tensor_file`.

    Args:
        path: the file.

    Returns:
        Arrays by field name, in native byte order, with the file's dtypes and shapes
        (angles of RGL files in radians).

    Raises:
        BSDFFormatError: the file cannot be read, lacks the `tensor_file` magic, has an
            unknown version or dtype, or its header or a field's payload is truncated.
    """
    path = Path(path)
    try:
        buf = path.read_bytes()
    except OSError as e:
        raise BSDFFormatError(f"{path}: cannot read tensor file ({e.strerror or e})") from e

    reader = _Reader(path, buf)
    magic = reader.take(len(_MAGIC), "the 12-byte magic")
    if magic != _MAGIC:
        raise BSDFFormatError(
            f"{path}: not a Mitsuba tensor_file (expected magic {_MAGIC!r}, got {magic!r})"
        )
    major, minor, n_fields = reader.unpack("<BBI", "version and field count")
    if (major, minor) != (1, 0):
        raise BSDFFormatError(f"{path}: tensor_file version {major}.{minor}; expected 1.0")

    # The whole header first, so that a file cut inside it says so.
    headers: list[tuple[str, int, int, tuple[int, ...]]] = []
    for k in range(n_fields):
        where = f"field {k + 1} of {n_fields}"
        (name_len,) = reader.unpack("<H", f"the name length of {where}")
        raw_name = reader.take(name_len, f"the name of {where}")
        try:
            name = raw_name.decode("utf-8")
        except UnicodeDecodeError:
            raise BSDFFormatError(f"{path}: {where} has a non-UTF-8 name {raw_name[:40]!r}") from None
        ndim, code, offset = reader.unpack("<HBQ", f"the header of field '{name}'")
        shape = reader.unpack(f"<{ndim}Q", f"the shape of field '{name}'") if ndim else ()
        if code not in _DTYPES:
            raise BSDFFormatError(
                f"{path}: field '{name}' has dtype code {code}; expected one of "
                f"{sorted(_DTYPES)} (1=u8 ... 10=f32, 11=f64)"
            )
        if any(name == h[0] for h in headers):
            raise BSDFFormatError(f"{path}: field '{name}' appears twice")
        headers.append((name, code, offset, shape))

    fields: dict[str, np.ndarray] = {}
    for name, code, offset, shape in headers:
        dtype = _DTYPES[code]
        count = int(np.prod(shape, dtype=np.uint64)) if shape else 1
        nbytes = count * dtype.itemsize
        if offset + nbytes > len(buf):
            raise BSDFFormatError(
                f"{path}: payload of field '{name}' truncated: expected {nbytes} bytes at "
                f"offset {offset}, the file has {len(buf)} bytes"
            )
        data = np.frombuffer(buf, dtype=dtype, count=count, offset=offset)
        fields[name] = data.reshape(shape).astype(dtype.newbyteorder("="))
    return fields


def load_bsdf(path: str | os.PathLike, gamma: float = 0.0) -> RGLMeasured:
    """Load an RGL `.bsdf` material (RGB version, isotropic or anisotropic).

    Args:
        path: the `<name>_rgb.bsdf` file.
        gamma: orientation of the material's tangent from x, radians.

    Returns:
        The JAX evaluator (`RGLMeasured`), values in 1/sr without the cosine factor.

    Raises:
        BSDFFormatError: the file is not a tensor_file (see `read_tensor_file`), is a
            spectral file, lacks a required field, or has a field of the wrong dtype or
            shape.
    """
    path = Path(path)
    fields = read_tensor_file(path)
    if "rgb" not in fields and "spectra" in fields:
        raise BSDFFormatError(
            f"{path}: spectral RGL file (field 'spectra'); expected the RGB version "
            "(field 'rgb', file <name>_rgb.bsdf)"
        )
    missing = [k for k in _FIELD_DTYPES if k not in fields]
    if missing:
        raise BSDFFormatError(
            f"{path}: missing field(s) {', '.join(missing)}; an RGL .bsdf file has "
            f"{', '.join(_FIELD_DTYPES)}"
        )
    for name, dtype in _FIELD_DTYPES.items():
        if fields[name].dtype != dtype:
            raise BSDFFormatError(
                f"{path}: field '{name}' has dtype {fields[name].dtype}; expected {dtype}"
            )
    _check_payloads(path, fields)
    try:
        return RGLMeasured.from_tables(fields, gamma=gamma)
    except ValueError as e:
        raise BSDFFormatError(f"{path}: {e}") from e


# Densities cannot be negative; 'rgb' can (out-of-gamut conversions of the spectral data,
# clamped at evaluation: RGLMeasured), so only its NaN / inf are errors.
_NON_NEGATIVE = ("ndf", "sigma", "vndf", "luminance")


def _check_payloads(path: Path, fields: dict[str, np.ndarray]) -> None:
    """BSDFFormatError naming the field and its first NaN / inf or negative density."""
    for name, a in fields.items():
        if a.dtype.kind != "f":
            continue
        bad = ~np.isfinite(a)
        if name in _NON_NEGATIVE:
            bad |= a < 0
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            idx = [int(i) for i in np.unravel_index(k, a.shape)] if a.ndim else []
            what = "non-finite or negative" if name in _NON_NEGATIVE else "non-finite"
            raise BSDFFormatError(
                f"{path}: field '{name}'{idx} = {float(a.reshape(-1)[k])!r} is {what} "
                f"({int(bad.sum())} such entries)"
            )


class _Reader:
    """Cursor over the header bytes; every short read is a truncation error."""

    def __init__(self, path: Path, buf: bytes):
        self.path, self.buf, self.pos = path, buf, 0

    def take(self, n: int, what: str) -> bytes:
        if self.pos + n > len(self.buf):
            raise BSDFFormatError(
                f"{self.path}: header truncated reading {what}: expected {n} bytes at "
                f"offset {self.pos}, the file has {len(self.buf)} bytes"
            )
        out = self.buf[self.pos : self.pos + n]
        self.pos += n
        return out

    def unpack(self, fmt: str, what: str) -> tuple:
        return struct.unpack(fmt, self.take(struct.calcsize(fmt), what))
