"""The acquisition journal: an appendable RUN.h5 that survives being killed at any moment.

Layout (the RUN.h5 of :mod:`slicejax.io.runs`, so ``slicejax reconstruct`` reads a journal
as it is, finished or not)::

    /samples/directions  float64 (N, 4)  theta_i, phi_i, theta_v, phi_v as measured, degrees
    /samples/values      float64 (N, 3)  RGB, 1/sr (what the sampler was given)
    /samples/step        int32   (N,)    batch that requested the sample (0 = intersections)
    /samples/flag        int8    (N,)    0 good; 1 first reading invalid, re-measured good;
                                         2 invalid twice (value kept as max(reading, 0);
                                         non-finite or beyond float32 range as 0)
    /samples/time        float64 (N,)    UTC time each row was journaled, POSIX seconds; NaN
                                         for rows of a journal written before timestamps
    /samples/sample, /samples/angle, /samples/channel  dimension scales; units per dataset
    attributes: format "slicejax-run", format_version, slicejax_version, conventions,
    placement, algorithm, plan (path, fingerprint), device, device_info, device_changes,
    sampler, command, resumes (each later session: row, command, time), journal_state
    ("running" | "stopped" | "complete"), stop_reason, ...

A journal written before timestamps existed resumes as it is: at its first write its HDF5
file gains /samples/time (NaN for the rows it had) and the dimension scales.

Why a write-ahead log as well. HDF5 without SWMR promises nothing about a file whose writer
dies in the middle of a flush, and a run that is killed at a random moment will eventually
be killed there. So every row goes first to ``RUN.h5.wal`` (one JSON object a line, written
with one ``write`` call, optionally ``fsync``-ed: durable against power loss) and then to
the HDF5 file (flushed). A sample counts as journaled once its WAL line is complete. On
resume :meth:`Journal.resume` reads both: a torn last WAL line is dropped (that sample was
never journaled and is measured again), rows that reached the WAL but not the HDF5 file are
appended to it, rows the HDF5 file holds beyond a WAL that lost its last lines are written
back to the WAL (the HDF5 row is the later state: it is written after its WAL line), and an
HDF5 file that is corrupt is rebuilt from the WAL; one that cannot be opened (in use,
permissions) is refused, never rebuilt. The WAL is deleted when the run completes.

One process at a time. ``RUN.h5.lock`` beside the journal is held with an exclusive
``flock`` from before the journal is read or created until it is closed (the kernel drops
it when the process dies); it holds the holder's pid, host and start time, which a refused
second process names.
"""

from __future__ import annotations

import datetime as _dt
import errno
import fcntl
import json
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

import slicejax
from slicejax.errors import InputError
from slicejax.io.files import Advised, atomic_path, atomic_write
from slicejax.io.runs import (
    FORMAT_VERSION,
    RUN_FORMAT,
    _attrs_out,
    command_line,
    conventions,
    decode_attrs,
    describe_samples,
)

__all__ = ["JournalError", "JournalRows", "Journal", "JournalLock", "wal_path", "lock_path", "real_path",
           "check_journal_path", "check_rows", "FLAG_OK", "FLAG_REMEASURED", "FLAG_INVALID"]

WAL_FORMAT = "slicejax-journal-wal"
WAL_VERSION = 1
FLAG_OK, FLAG_REMEASURED, FLAG_INVALID = 0, 1, 2
_CHUNK = 512


class JournalError(Advised, InputError):
    """A journal cannot be created or resumed (one-line message; ``advice`` "resume" or
    "new_journal" with the fact ``journal``, the path, when the caller may word the advice)."""


@dataclass
class JournalRows:
    """Journaled samples in measurement order.

    Attributes:
        directions: (N, 4) degrees. values: (N, 3) 1/sr. step: (N,) int. flag: (N,) int.
        time: (N,) float64 UTC POSIX seconds each row was journaled (NaN: not recorded).
    """

    directions: np.ndarray
    values: np.ndarray
    step: np.ndarray
    flag: np.ndarray
    time: np.ndarray | None = None

    def __post_init__(self):
        if self.time is None:
            self.time = np.full(len(self.step), np.nan)

    def __len__(self) -> int:
        return len(self.step)

    @classmethod
    def empty(cls) -> "JournalRows":
        return cls(np.zeros((0, 4)), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))

    def tail(self, n: int) -> "JournalRows":
        """The rows from ``n`` on."""
        return JournalRows(self.directions[n:], self.values[n:], self.step[n:], self.flag[n:], self.time[n:])

    def head(self, n: int) -> "JournalRows":
        return JournalRows(self.directions[:n], self.values[:n], self.step[:n], self.flag[:n], self.time[:n])

    def equals(self, other: "JournalRows") -> bool:
        """Bit-equal rows (NaN equal to NaN)."""
        return (len(self) == len(other)
                and np.array_equal(self.directions, other.directions)
                and np.array_equal(self.values, other.values, equal_nan=True)
                and np.array_equal(self.step, other.step) and np.array_equal(self.flag, other.flag)
                and np.array_equal(self.time, other.time, equal_nan=True))


def real_path(path) -> Path:
    """The journal's own file: symlinks resolved (the parent's, for a journal not created yet)."""
    p = Path(path)
    if p.exists() or p.is_symlink():
        return Path(os.path.realpath(p))
    return Path(os.path.realpath(p.parent)) / p.name


def wal_path(path) -> Path:
    # named after the real file, so a symlink to a journal finds the journal's own WAL
    p = real_path(path)
    return p.with_name(p.name + ".wal")


def lock_path(path) -> Path:
    # named after the real file, so a symlink to a journal in use cannot take a second lock
    p = real_path(path)
    return p.with_name(p.name + ".lock")


def check_journal_path(path) -> Path:
    """The journal's path, refused (one line) when it cannot be a journal: a folder, or in a
    folder that does not exist or cannot be written (checked before any device I/O)."""
    p = Path(path)
    if p.is_dir():
        raise JournalError(f"{p}: is a folder; give the path of a RUN.h5 file")
    parent = p.parent
    if not parent.is_dir():
        raise JournalError(f"{p}: folder {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise JournalError(f"{p}: folder {parent} is not writable")
    for side in (wal_path(p), lock_path(p)):
        if side.is_dir():
            raise JournalError(f"{p}: {side.name} beside it is a folder")
    return p


class JournalLock:
    """An exclusive ``flock`` on ``RUN.h5.lock`` (module docstring); refuses at once when
    another process holds it. Released by :meth:`release` or by the process ending."""

    def __init__(self, path):
        self.journal = Path(path)
        self.path = lock_path(path)
        self._fd: int | None = None
        # a holder may delete the file between our open and our lock (release unlinks it);
        # then the lock is on a dead inode and we try again; two tries suffice, the bound is a guard
        for _ in range(16):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            except OSError as e:
                raise JournalError(f"{self.journal}: cannot create the lock file "
                                   f"{self.path.name} ({e.strerror or e})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                holder = _holder(fd)
                os.close(fd)
                if e.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    raise JournalError(f"{self.journal}: cannot lock {self.path.name} "
                                       f"({e.strerror or e})") from None
                raise JournalError(f"{self.journal}: in use by another acquisition ({holder}); "
                                   f"wait for it to end or stop it first") from None
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self._fd = fd
                break
            os.close(fd)
        else:
            raise JournalError(f"{self.journal}: could not lock {self.path.name}")
        me = {"pid": os.getpid(), "host": socket.gethostname(),
              "started": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")}
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, (json.dumps(me) + "\n").encode(), 0)

    def release(self) -> None:
        """Delete the lock file and let go (in this order: a process that opened the old
        file sees it was unlinked and tries again)."""
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "JournalLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _holder(fd: int) -> str:
    """The lock holder as written in its lock file, for the refusal message."""
    try:
        h = json.loads(os.pread(fd, 4096, 0).decode() or "null")
        return f"pid {int(h['pid'])} on {str(h['host'])[:60]} since {str(h['started'])[:32]}"
    except (OSError, ValueError, TypeError, KeyError, UnicodeDecodeError):
        return "holder not yet recorded"


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    for _ in range(len(data) + 1):  # os.write may write less than asked; each round writes >= 1
        if not view:
            return
        view = view[os.write(fd, view):]
    raise OSError("write made no progress")


def _wal_line(i: int, d, v, s: int, f: int, t: float) -> bytes:
    return (json.dumps({"i": i, "s": int(s), "f": int(f), "d": [float(x) for x in d],
                        "v": [float(x) for x in v], "t": float(t)}) + "\n").encode()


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
    d, v, s, f, t = [], [], [], [], []
    for k, raw in enumerate(lines[1:]):
        try:
            r = json.loads(raw)
            ok = r["i"] == k and len(r["d"]) == 4 and len(r["v"]) == 3
            tk = float(r.get("t", np.nan))  # lines written before timestamps have none
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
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
        t.append(tk)
    rows = JournalRows(np.asarray(d, np.float64).reshape(-1, 4), np.asarray(v, np.float64).reshape(-1, 3),
                       np.asarray(s, np.int64), np.asarray(f, np.int64), np.asarray(t, np.float64))
    return head.get("attrs", {}), rows, good_end


def _read_h5(path: Path) -> tuple[dict, JournalRows] | None:
    """(attrs, rows) of a journal's HDF5 file, or None when it is corrupt (not HDF5,
    truncated, damaged datasets). A file that cannot be opened for another reason (in use by
    another process, permissions) raises: rebuilding over a live file destroys it."""
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        # HDF5's own corruption errors carry no errno; a lock conflict or a refused open
        # does (BlockingIOError, PermissionError, ...)
        if e.errno is not None or "unable to lock" in str(e).lower():
            raise JournalError(f"{path}: cannot open it ({' '.join(str(e).split())[:120]}); "
                               f"is another program using it?") from None
        return None
    try:
        with f:
            g = f["samples"]
            rows = JournalRows(g["directions"][...].astype(np.float64), g["values"][...].astype(np.float64),
                               g["step"][...].astype(np.int64),
                               g["flag"][...].astype(np.int64) if "flag" in g else
                               np.zeros(g["step"].shape[0], np.int64),
                               g["time"][...].astype(np.float64) if "time" in g else None)
            attrs = decode_attrs(f.attrs)
    except (OSError, KeyError, ValueError, RuntimeError, TypeError):
        return None
    n = len(rows.step)
    if (rows.directions.shape != (n, 4) or rows.values.shape != (n, 3) or rows.flag.shape != (n,)
            or rows.time.shape != (n,)):
        return None
    return attrs, rows


def _journal_kind(path: Path, attrs: dict) -> None:
    """Refuse an HDF5 file that is not an acquisition journal (one line)."""
    if attrs.get("format") != RUN_FORMAT:
        raise JournalError(f"{path}: not a slicejax run file")
    if "journal_state" not in attrs:
        # slicejax writes run files without a journal state only from `slicejax simulate`
        raise JournalError(f"{path}: {path.name} is a simulate result, not an acquisition "
                           f"journal; give acquire a new journal path", "new_journal",
                           journal=str(path), name=path.name)


def _sane(rows: JournalRows) -> bool:
    """Rows that could have been journaled: finite directions, known flags, batches in order."""
    return (bool(np.all(np.isfinite(rows.directions))) and bool(np.all(np.isin(rows.flag, (0, 1, 2))))
            and bool(np.all(np.diff(rows.step) >= 0)) and bool(np.all(rows.step >= 0)))


def _create_h5(path: Path, attrs: dict, rows: JournalRows) -> None:
    """Write a journal HDF5 file with ``rows`` atomically (temporary name, then rename)."""
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            g = f.create_group("samples")
            g.create_dataset("directions", data=rows.directions, maxshape=(None, 4), chunks=(_CHUNK, 4))
            g.create_dataset("values", data=rows.values, maxshape=(None, 3), chunks=(_CHUNK, 3))
            g.create_dataset("step", data=rows.step.astype(np.int32), maxshape=(None,), chunks=(_CHUNK,))
            g.create_dataset("flag", data=rows.flag.astype(np.int8), maxshape=(None,), chunks=(_CHUNK,))
            g.create_dataset("time", data=rows.time, maxshape=(None,), chunks=(_CHUNK,))
            describe_samples(g, _DATASETS)
            _attrs_out(f, {"format": RUN_FORMAT, "format_version": FORMAT_VERSION,
                           "slicejax_version": slicejax.__version__,
                           "conventions": conventions(_theta_max(attrs)), **attrs})


def _theta_max(attrs: dict):
    pl = attrs.get("placement")
    return pl.get("theta_max") if isinstance(pl, dict) else None


def _upgrade(f, attrs: dict) -> None:
    """Give a journal written before timestamps and dimension scales both (NaN times for
    the rows it has)."""
    g = f["samples"]
    if "time" not in g:
        g.create_dataset("time", data=np.full(g["step"].shape[0], np.nan), maxshape=(None,), chunks=(_CHUNK,))
    if "angle" not in g:
        describe_samples(g, _DATASETS)
    if "conventions" not in f.attrs:
        _attrs_out(f, {"conventions": conventions(_theta_max(attrs))})


def _create_wal(path: Path, attrs: dict, rows: JournalRows, fsync: bool) -> None:
    head = json.dumps({"wal": WAL_FORMAT, "version": WAL_VERSION, "attrs": attrs}) + "\n"
    body = b"".join(_wal_line(i, rows.directions[i], rows.values[i], rows.step[i], rows.flag[i], rows.time[i])
                    for i in range(len(rows)))
    with atomic_write(path, "wb", fsync=fsync) as fh:
        fh.write(head.encode() + body)


_FILE_KEYS = ("format", "format_version", "slicejax_version", "conventions")
_DATASETS = ("directions", "values", "step", "flag", "time")


def _wal_attrs(attrs: dict) -> dict:
    return {k: v for k, v in attrs.items() if k not in _FILE_KEYS}


_STATES = ("running", "stopped", "complete")
_F32_MAX = float(np.finfo(np.float32).max)


def check_rows(path, attrs: dict, rows: JournalRows) -> None:
    """Refuse (one line naming the journal, the first bad row and its value) a journal that
    acquire cannot have written: a state other than running/stopped/complete, or a row whose
    value is non-finite, negative or beyond float32 range (invalid readings are journaled as
    0), whose flag is not 0/1/2, whose step is negative or out of order, or whose direction is
    not finite. Read-only: called before anything is written."""
    state = attrs.get("journal_state")
    if state not in _STATES:
        raise JournalError(f"{path}: journal_state {str(state)[:40]!r} is not running, stopped "
                           f"or complete; refused, the file is unchanged")
    with np.errstate(invalid="ignore"):
        bad = {"value": ~np.all(np.isfinite(rows.values) & (rows.values >= 0) & (rows.values <= _F32_MAX), axis=1),
               "flag": ~np.isin(rows.flag, (FLAG_OK, FLAG_REMEASURED, FLAG_INVALID)),
               "step": (rows.step < 0) | np.r_[False, np.diff(rows.step) < 0],
               "direction": ~np.all(np.isfinite(rows.directions), axis=1)}
    first = {k: int(np.argmax(b)) for k, b in bad.items() if b.any()}
    if not first:
        return
    what = min(first, key=first.get)
    i = first[what]
    val = {"value": rows.values, "flag": rows.flag, "step": rows.step, "direction": rows.directions}[what][i]
    shown = json.dumps(np.asarray(val).tolist())[:80]
    raise JournalError(f"{path}: row {i} has {what} {shown}, which acquire never journals "
                       f"(edited or damaged?); refused, the file is unchanged")


@dataclass
class _Look:
    """A read-only look at a journal: what resume will hold, and what it has to repair."""

    attrs: dict
    rows: JournalRows
    h5: tuple[dict, JournalRows] | None
    wal: tuple[dict, JournalRows, int] | None  # header attrs, rows, valid byte length


class Journal:
    """An open journal (append-only). Use :meth:`create` or :meth:`resume`.

    Nothing is written to a resumed journal before the first append, attribute update or
    :meth:`close` that changes it: a resume refused at any point leaves the files as they were.

    Args:
        fsync: fsync the WAL after every append (survives power loss, not only a killed
            process); costs a disk flush per request.
        lock: the :class:`JournalLock` the caller holds; without one the journal takes
            its own and releases it on :meth:`close`.
    """

    def __init__(self, path: Path, attrs: dict, rows: JournalRows, fsync: bool, notes: list[str],
                 lock: JournalLock, owns_lock: bool, wal_missing: bool = False, resumed: bool = False):
        self.path = Path(path)
        self.wal = wal_path(path)
        self.attrs = attrs
        self.fsync = fsync
        self.notes = notes  # what resume had to repair, for the report
        self._lock, self._owns_lock = lock, owns_lock
        self._rows = [rows]
        self._n = len(rows)
        self._wal_missing = wal_missing  # a completed journal's WAL, recreated at the first write
        self._resumed = resumed
        self._h5, self._fd, self._ds = None, None, {}
        self._closed = False

    @property
    def opened(self) -> bool:
        """Whether this session has opened the files for writing."""
        return self._h5 is not None

    def _open(self) -> None:
        """Open both files for writing (first write of the session): the journal is running."""
        if self._h5 is not None:
            return
        if self._closed:
            raise JournalError(f"{self.path}: the journal is closed")
        if self._wal_missing:
            _create_wal(self.wal, _wal_attrs(self.attrs), self.rows(), self.fsync)
            self._wal_missing = False
        fd = os.open(self.wal, os.O_WRONLY | os.O_APPEND)
        try:
            h5 = h5py.File(self.path, "a")
        except OSError as e:
            os.close(fd)
            raise JournalError(f"{self.path}: cannot open it for writing "
                               f"({' '.join(str(e).split())[:120]})") from None
        self._fd, self._h5 = fd, h5
        _upgrade(h5, self.attrs)
        # dataset handles kept open: looking them up per append costs more than the write
        self._ds = {k: h5["samples"][k] for k in (*_DATASETS, "sample")}
        h5.attrs["journal_state"] = "running"
        h5.flush()
        if self._resumed:  # each later session's command line, after the creating one's (`command`)
            prev = self.attrs.get("resumes")
            self.update_attrs(resumes=[*(prev if isinstance(prev, list) else []),
                                       {"row": self._n, "command": command_line(),
                                        "time": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")}])

    # -- opening
    @classmethod
    def create(cls, path, attrs: dict, fsync: bool = True, lock: JournalLock | None = None) -> "Journal":
        """Start a new journal; refuses to overwrite an existing one."""
        # the real file: a rename onto a symlink would replace the link, not the journal
        path = real_path(check_journal_path(path))
        own = lock is None
        lock = lock or JournalLock(path)
        try:
            if path.exists() or wal_path(path).exists():
                raise JournalError(f"{path}: exists; resume it to continue, or choose a new name", "resume",
                                   journal=str(path))
            attrs = {**attrs, "journal_state": "running"}
            rows = JournalRows.empty()
            _create_wal(wal_path(path), attrs, rows, fsync)
            _create_h5(path, attrs, rows)
            j = cls(path, attrs, rows, fsync, [], lock, own)
            j._open()
            return j
        except BaseException:
            if own:
                lock.release()
            raise

    @classmethod
    def resume(cls, path, fsync: bool = True, lock: JournalLock | None = None, check=None) -> "Journal":
        """Reopen a journal, reconciling the WAL and the HDF5 file (module docstring).

        ``check(attrs, rows)`` may refuse the journal (raise); it runs, like
        :func:`check_rows`, on a read-only look, before any repair is written."""
        path = real_path(check_journal_path(path))  # as in create
        own = lock is None
        lock = lock or JournalLock(path)
        try:
            look = cls._inspect(path)
            check_rows(path, look.attrs, look.rows)
            if check is not None:
                check(look.attrs, look.rows)
            notes = cls._repair(path, look, fsync)
            return cls(path, look.attrs, look.rows, fsync, notes, lock, own, wal_missing=look.wal is None,
                       resumed=True)
        except BaseException:
            if own:
                lock.release()
            raise

    @staticmethod
    def _inspect(path: Path) -> _Look:
        """Read both files and check that they agree; writes nothing."""
        wal = wal_path(path)
        h5 = _read_h5(path) if path.exists() else None
        if h5 is not None:
            _journal_kind(path, h5[0])
        if wal.exists():
            wattrs, wrows, good_end = _read_wal(wal)
            if h5 is None:
                return _Look(wattrs, wrows, None, (wattrs, wrows, good_end))
            hrows = h5[1]
            if not (hrows.head(len(wrows)).equals(wrows) if len(hrows) >= len(wrows)
                    else wrows.head(len(hrows)).equals(hrows)):
                raise JournalError(f"{path}: the HDF5 file and its write-ahead log disagree "
                                   f"({len(hrows)} vs {len(wrows)} samples)")
            if len(hrows) > len(wrows) and not _sane(hrows):
                raise JournalError(f"{path}: the HDF5 file holds {len(hrows) - len(wrows)} rows beyond "
                                   f"its write-ahead log that are not valid journal rows")
            return _Look(h5[0], wrows if len(wrows) > len(hrows) else hrows, h5, (wattrs, wrows, good_end))
        if h5 is None:
            if path.exists():
                raise JournalError(f"{path}: not a readable journal and no {wal.name} to rebuild it from")
            raise JournalError(f"{path}: no such journal")
        return _Look(h5[0], h5[1], h5, None)

    @staticmethod
    def _repair(path: Path, look: _Look, fsync: bool) -> list[str]:
        """Bring the two files into agreement (after the checks); the notes say what was done."""
        notes: list[str] = []
        if look.wal is None:
            return notes  # a completed journal: its WAL is recreated at the first write
        wal = wal_path(path)
        wattrs, wrows, good_end = look.wal
        if good_end < wal.stat().st_size:
            os.truncate(wal, good_end)
            notes.append("dropped a torn last line of the write-ahead log")
        if look.h5 is None:
            _create_h5(path, wattrs, wrows)
            notes.append(f"rebuilt {path.name} from the write-ahead log ({len(wrows)} samples)")
            return notes
        hrows = look.h5[1]
        if len(wrows) > len(hrows):
            with h5py.File(path, "a") as f:
                _upgrade(f, look.attrs)
                _append_h5(f["samples"], wrows.tail(len(hrows)))
            notes.append(f"recovered {len(wrows) - len(hrows)} samples from the write-ahead log")
        elif len(hrows) > len(wrows):
            # the WAL lost its last lines (torn, or not yet on disk at a power cut) while
            # the HDF5 file kept the rows, which are written after their WAL lines
            k = len(wrows)
            data = b"".join(_wal_line(k + i, hrows.directions[k + i], hrows.values[k + i],
                                      hrows.step[k + i], hrows.flag[k + i], hrows.time[k + i])
                            for i in range(len(hrows) - k))
            fd = os.open(wal, os.O_WRONLY | os.O_APPEND)
            try:
                _write_all(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
            notes.append(f"recovered {len(hrows) - k} samples from {path.name} into the write-ahead log "
                         f"(its last lines were lost)")
        return notes

    def update_attrs(self, **attrs) -> None:
        """Record attributes in both files: the HDF5 file, then the WAL's header (the WAL
        is rewritten atomically, so a rebuild from it keeps them)."""
        self._open()
        _attrs_out(self._h5, attrs)
        self._h5.flush()
        self.attrs.update(attrs)
        _create_wal(self.wal, _wal_attrs(self.attrs), self.rows(), self.fsync)
        old, self._fd = self._fd, os.open(self.wal, os.O_WRONLY | os.O_APPEND)
        os.close(old)

    # -- use
    def rows(self) -> JournalRows:
        if len(self._rows) > 1:
            r = self._rows
            self._rows = [JournalRows(np.concatenate([x.directions for x in r]),
                                      np.concatenate([x.values for x in r]),
                                      np.concatenate([x.step for x in r]),
                                      np.concatenate([x.flag for x in r]),
                                      np.concatenate([x.time for x in r]))]
        return self._rows[0]

    def __len__(self) -> int:
        return self._n

    def append(self, directions, values, step: int, flags, times=None) -> None:
        """Journal measured samples: WAL (then fsync if asked), then HDF5 (flushed). When
        this returns the samples are safe.

        Args:
            times: UTC POSIX seconds of each reading (scalar or (B,)); default now."""
        self._open()
        d = np.asarray(directions, np.float64).reshape(-1, 4)
        v = np.asarray(values, np.float64).reshape(-1, 3)
        f = np.asarray(flags, np.int64).reshape(-1)
        s = np.full(len(d), int(step), np.int64)
        t = np.broadcast_to(np.asarray(time.time() if times is None else times, np.float64), (len(d),)).copy()
        data = b"".join(_wal_line(self._n + i, d[i], v[i], step, f[i], t[i]) for i in range(len(d)))
        _write_all(self._fd, data)
        if self.fsync:
            os.fsync(self._fd)
        rows = JournalRows(d, v, s, f, t)
        _append_h5(self._ds, rows)
        self._h5.flush()
        self._rows.append(rows)
        self._n += len(d)

    def close(self, state: str = "stopped", **attrs) -> None:
        """Close both files; ``state="complete"`` also deletes the WAL (the HDF5 file is
        then the whole record)."""
        if self._closed:
            return
        self._open()
        _attrs_out(self._h5, {"journal_state": state, **attrs})
        self._h5.flush()
        self._h5.close()
        self._h5, self._ds = None, {}
        os.close(self._fd)
        self._closed = True
        if state == "complete":
            self.wal.unlink(missing_ok=True)
        if self._owns_lock:
            self._lock.release()

    def release(self) -> None:
        """Let go without writing anything more (a refused resume: the files stay as they were)."""
        if self._closed:
            return
        if self._h5 is not None:
            self._h5.close()
            os.close(self._fd)
            self._h5, self._ds = None, {}
        self._closed = True
        if self._owns_lock:
            self._lock.release()


def _append_h5(g, rows: JournalRows) -> None:
    """Append rows to the five datasets of ``g`` (a group or a dict of datasets)."""
    n0, k = g["step"].shape[0], len(rows)
    if k == 0:
        return
    for name, data in (("directions", rows.directions), ("values", rows.values), ("step", rows.step),
                       ("flag", rows.flag), ("time", rows.time)):
        ds = g[name]
        ds.resize(n0 + k, axis=0)
        ds[n0:] = data
    if "sample" in g:  # the rows' dimension scale: no data, only its length
        g["sample"].resize(n0 + k, axis=0)
