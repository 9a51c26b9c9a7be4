"""The acquisition journal: an appendable RUN.h5 that survives being killed at any moment.

Layout (the RUN.h5 of :mod:`slicejax.io.runs`, so ``slicejax reconstruct`` reads a journal
as it is, finished or not)::

    /samples/directions  float64 (N, 4)  theta_i, phi_i, theta_v, phi_v as measured, degrees
    /samples/values      float64 (N, 3)  RGB, 1/sr (what the sampler was given)
    /samples/step        int32   (N,)    batch that requested the sample (0 = intersections)
    /samples/flag        int8    (N,)    0 good; 1 first reading invalid, re-measured good;
                                         2 invalid twice (value kept as max(reading, 0),
                                         non-finite as 0)
    attributes: format "slicejax-run", format_version, slicejax_version, placement,
    algorithm, plan (path, fingerprint), device, sampler, journal_state
    ("running" | "stopped" | "complete"), stop_reason, ...

Why a write-ahead log as well. HDF5 without SWMR promises nothing about a file whose writer
dies in the middle of a flush, and a run that is killed at a random moment will eventually
be killed there. So every row goes first to ``RUN.h5.wal`` (one JSON object a line, written
with one ``write`` call, optionally ``fsync``-ed: durable against power loss) and then to
the HDF5 file (flushed). A sample counts as journaled once its WAL line is complete. On
resume :meth:`Journal.resume` reads both: a torn last WAL line is dropped (that sample was
never journaled and is measured again), rows that reached the WAL but not the HDF5 file are
appended to it, and an HDF5 file that cannot be read is rebuilt from the WAL. The WAL is
deleted when the run completes.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

import slicejax
from slicejax.io.files import temp_beside
from slicejax.io.runs import FORMAT_VERSION, RUN_FORMAT, _attrs_out, decode_attrs

__all__ = ["JournalError", "JournalRows", "Journal", "wal_path", "FLAG_OK", "FLAG_REMEASURED",
           "FLAG_INVALID"]

WAL_FORMAT = "slicejax-journal-wal"
WAL_VERSION = 1
FLAG_OK, FLAG_REMEASURED, FLAG_INVALID = 0, 1, 2
_CHUNK = 512


class JournalError(ValueError):
    """A journal cannot be created or resumed (one-line message)."""


@dataclass
class JournalRows:
    """Journaled samples in measurement order.

    Attributes:
        directions: (N, 4) degrees. values: (N, 3) 1/sr. step: (N,) int. flag: (N,) int.
    """

    directions: np.ndarray
    values: np.ndarray
    step: np.ndarray
    flag: np.ndarray

    def __len__(self) -> int:
        return len(self.step)

    @classmethod
    def empty(cls) -> "JournalRows":
        return cls(np.zeros((0, 4)), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64))

    def head(self, n: int) -> "JournalRows":
        return JournalRows(self.directions[:n], self.values[:n], self.step[:n], self.flag[:n])

    def equals(self, other: "JournalRows") -> bool:
        """Bit-equal rows (NaN equal to NaN)."""
        return (len(self) == len(other)
                and np.array_equal(self.directions, other.directions)
                and np.array_equal(self.values, other.values, equal_nan=True)
                and np.array_equal(self.step, other.step) and np.array_equal(self.flag, other.flag))


def wal_path(path) -> Path:
    p = Path(path)
    return p.with_name(p.name + ".wal")


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    for _ in range(len(data) + 1):  # os.write may write less than asked; each round writes >= 1
        if not view:
            return
        view = view[os.write(fd, view):]
    raise OSError("write made no progress")


def _wal_line(i: int, d, v, s: int, f: int) -> bytes:
    return (json.dumps({"i": i, "s": int(s), "f": int(f), "d": [float(x) for x in d],
                        "v": [float(x) for x in v]}) + "\n").encode()


def _read_wal(path: Path) -> tuple[dict, JournalRows, int]:
    """(header attrs, rows, byte length of the valid part). A torn last line is left out."""
    data = path.read_bytes()
    lines = data.split(b"\n")
    # the piece after the last newline is empty or a torn line
    good_end = len(data) - len(lines[-1])
    lines = lines[:-1]
    if not lines:
        raise JournalError(f"{path}: empty write-ahead log")
    try:
        head = json.loads(lines[0])
    except json.JSONDecodeError:
        raise JournalError(f"{path}: first line is not a slicejax journal header") from None
    if not isinstance(head, dict) or head.get("wal") != WAL_FORMAT:
        raise JournalError(f"{path}: not a slicejax journal write-ahead log")
    if head.get("version") != WAL_VERSION:
        raise JournalError(f"{path}: write-ahead log version {head.get('version')!r}, "
                           f"this slicejax reads {WAL_VERSION}")
    d, v, s, f = [], [], [], []
    for k, raw in enumerate(lines[1:]):
        try:
            r = json.loads(raw)
            ok = r["i"] == k and len(r["d"]) == 4 and len(r["v"]) == 3
        except (json.JSONDecodeError, KeyError, TypeError):
            ok = False
        if not ok:
            if k == len(lines) - 2:  # a damaged final line: never journaled
                good_end -= len(raw) + 1
                break
            raise JournalError(f"{path}: line {k + 2} is damaged in the middle of the log")
        d.append(r["d"])
        v.append(r["v"])
        s.append(r["s"])
        f.append(r["f"])
    rows = JournalRows(np.asarray(d, np.float64).reshape(-1, 4), np.asarray(v, np.float64).reshape(-1, 3),
                       np.asarray(s, np.int64), np.asarray(f, np.int64))
    return head.get("attrs", {}), rows, good_end


def _read_h5(path: Path) -> tuple[dict, JournalRows] | None:
    """(attrs, rows) of a journal's HDF5 file, or None when it cannot be read."""
    try:
        with h5py.File(path, "r") as f:
            g = f["samples"]
            rows = JournalRows(g["directions"][...].astype(np.float64), g["values"][...].astype(np.float64),
                               g["step"][...].astype(np.int64),
                               g["flag"][...].astype(np.int64) if "flag" in g else
                               np.zeros(g["step"].shape[0], np.int64))
            attrs = decode_attrs(f.attrs)
    except (OSError, KeyError, ValueError, RuntimeError):
        return None
    n = len(rows.step)
    if rows.directions.shape != (n, 4) or rows.values.shape != (n, 3) or rows.flag.shape != (n,):
        return None
    return attrs, rows


def _create_h5(path: Path, attrs: dict, rows: JournalRows) -> None:
    """Write a journal HDF5 file with ``rows`` atomically (temporary name, then rename)."""
    path, tmp = temp_beside(path)
    with h5py.File(tmp, "w") as f:
        g = f.create_group("samples")
        g.create_dataset("directions", data=rows.directions, maxshape=(None, 4), chunks=(_CHUNK, 4))
        g.create_dataset("values", data=rows.values, maxshape=(None, 3), chunks=(_CHUNK, 3))
        g.create_dataset("step", data=rows.step.astype(np.int32), maxshape=(None,), chunks=(_CHUNK,))
        g.create_dataset("flag", data=rows.flag.astype(np.int8), maxshape=(None,), chunks=(_CHUNK,))
        _attrs_out(f, {"format": RUN_FORMAT, "format_version": FORMAT_VERSION,
                       "slicejax_version": slicejax.__version__, **attrs})
    os.replace(tmp, path)


def _create_wal(path: Path, attrs: dict, rows: JournalRows, fsync: bool) -> None:
    path, tmp = temp_beside(path)
    head = json.dumps({"wal": WAL_FORMAT, "version": WAL_VERSION, "attrs": attrs}) + "\n"
    body = b"".join(_wal_line(i, rows.directions[i], rows.values[i], rows.step[i], rows.flag[i])
                    for i in range(len(rows)))
    with open(tmp, "wb") as fh:
        fh.write(head.encode() + body)
        fh.flush()
        if fsync:
            os.fsync(fh.fileno())
    os.replace(tmp, path)


class Journal:
    """An open journal (append-only). Use :meth:`create` or :meth:`resume`.

    Args:
        fsync: fsync the WAL after every append (survives power loss, not only a killed
            process); costs a disk flush per request.
    """

    def __init__(self, path: Path, attrs: dict, rows: JournalRows, fsync: bool, notes: list[str]):
        self.path = Path(path)
        self.wal = wal_path(path)
        self.attrs = attrs
        self.fsync = fsync
        self.notes = notes  # what resume had to repair, for the report
        self._rows = [rows]
        self._n = len(rows)
        self._fd = os.open(self.wal, os.O_WRONLY | os.O_APPEND)
        self._h5 = h5py.File(self.path, "a")
        # dataset handles kept open: looking them up per append costs more than the write
        self._ds = {k: self._h5["samples"][k] for k in ("directions", "values", "step", "flag")}
        self._h5.attrs["journal_state"] = "running"
        self._h5.flush()

    # -- opening
    @classmethod
    def create(cls, path, attrs: dict, fsync: bool = True) -> "Journal":
        """Start a new journal; refuses to overwrite an existing one."""
        path = Path(path)
        if path.exists() or wal_path(path).exists():
            raise JournalError(f"--journal {path}: exists; pass --resume to continue it, or choose a new name")
        path.parent.mkdir(parents=True, exist_ok=True)
        attrs = {**attrs, "journal_state": "running"}
        rows = JournalRows.empty()
        _create_wal(wal_path(path), attrs, rows, fsync)
        _create_h5(path, attrs, rows)
        return cls(path, attrs, rows, fsync, [])

    @classmethod
    def resume(cls, path, fsync: bool = True) -> "Journal":
        """Reopen a journal, reconciling the WAL and the HDF5 file (module docstring)."""
        path = Path(path)
        wal = wal_path(path)
        notes: list[str] = []
        h5 = _read_h5(path) if path.exists() else None
        if wal.exists():
            wattrs, wrows, good_end = _read_wal(wal)
            if good_end < wal.stat().st_size:
                os.truncate(wal, good_end)
                notes.append("dropped a torn last line of the write-ahead log")
            if h5 is None:
                _create_h5(path, wattrs, wrows)
                notes.append(f"rebuilt {path.name} from the write-ahead log ({len(wrows)} samples)")
                attrs, rows = wattrs, wrows
            else:
                attrs, hrows = h5
                if len(hrows) > len(wrows) or not wrows.head(len(hrows)).equals(hrows):
                    raise JournalError(f"{path}: the HDF5 file and its write-ahead log disagree "
                                       f"({len(hrows)} vs {len(wrows)} samples)")
                if len(wrows) > len(hrows):
                    with h5py.File(path, "a") as f:
                        _append_h5(f["samples"], wrows.directions[len(hrows):], wrows.values[len(hrows):],
                                   wrows.step[len(hrows):], wrows.flag[len(hrows):])
                    notes.append(f"recovered {len(wrows) - len(hrows)} samples from the write-ahead log")
                rows = wrows
        else:
            if h5 is None:
                if path.exists():
                    raise JournalError(f"--journal {path}: not a readable journal and no {wal.name} to rebuild it from")
                raise JournalError(f"--journal {path}: no such journal")
            attrs, rows = h5
            if attrs.get("format") != RUN_FORMAT:
                raise JournalError(f"--journal {path}: not a slicejax run file")
            _create_wal(wal, {k: v for k, v in attrs.items()
                              if k not in ("format", "format_version", "slicejax_version")}, rows, fsync)
        return cls(path, attrs, rows, fsync, notes)

    # -- use
    def rows(self) -> JournalRows:
        if len(self._rows) > 1:
            r = self._rows
            self._rows = [JournalRows(np.concatenate([x.directions for x in r]),
                                      np.concatenate([x.values for x in r]),
                                      np.concatenate([x.step for x in r]),
                                      np.concatenate([x.flag for x in r]))]
        return self._rows[0]

    def __len__(self) -> int:
        return self._n

    def append(self, directions, values, step: int, flags) -> None:
        """Journal measured samples: WAL (then fsync if asked), then HDF5 (flushed). When
        this returns the samples are safe."""
        d = np.asarray(directions, np.float64).reshape(-1, 4)
        v = np.asarray(values, np.float64).reshape(-1, 3)
        f = np.asarray(flags, np.int64).reshape(-1)
        s = np.full(len(d), int(step), np.int64)
        data = b"".join(_wal_line(self._n + i, d[i], v[i], step, f[i]) for i in range(len(d)))
        _write_all(self._fd, data)
        if self.fsync:
            os.fsync(self._fd)
        _append_h5(self._ds, d, v, s, f)
        self._h5.flush()
        self._rows.append(JournalRows(d, v, s, f))
        self._n += len(d)

    def close(self, state: str = "stopped", **attrs) -> None:
        """Close both files; ``state="complete"`` also deletes the WAL (the HDF5 file is
        then the whole record)."""
        if self._h5 is None:
            return
        _attrs_out(self._h5, {"journal_state": state, **attrs})
        self._h5.flush()
        self._h5.close()
        self._h5, self._ds = None, {}
        os.close(self._fd)
        if state == "complete":
            self.wal.unlink(missing_ok=True)


def _append_h5(g, d, v, s, fl) -> None:
    """Append rows to the four datasets of ``g`` (a group or a dict of datasets)."""
    n0, k = g["step"].shape[0], len(s)
    if k == 0:
        return
    for name, data in (("directions", d), ("values", v), ("step", s), ("flag", fl)):
        ds = g[name]
        ds.resize(n0 + k, axis=0)
        ds[n0:] = data
