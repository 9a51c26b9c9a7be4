"""Files written atomically: to a temporary name beside the target, synced, then renamed
over it (``os.replace``), so an interruption leaves the old file or the new one, never a
part (:func:`atomic_write`, :func:`atomic_path`, the one way slicejax writes a file it
replaces); and the check every command makes of an output path before doing any work."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from slicejax.errors import OneLineError

__all__ = ["Advised", "OutputPathError", "atomic_path", "atomic_write", "temp_beside", "check_output",
           "same_file"]


class Advised:
    """Mixin of an error whose message ends in advice that its caller may word otherwise (the
    CLI names its options): ``advice`` is the key of that advice, ``facts`` the values its
    wording needs, ``where`` a prefix callers added (:meth:`within`)."""

    def __init__(self, message: str, advice: str | None = None, **facts):
        super().__init__(message)
        self.advice, self.facts = advice, facts

    def within(self, prefix: str):
        """The same error with ``prefix`` before its message (and its ``where`` fact)."""
        facts = {**self.facts, "where": prefix + self.facts.get("where", "")}
        return type(self)(prefix + str(self), self.advice, **facts)


class OutputPathError(OneLineError):
    """An output path cannot be written, or would overwrite an input."""


def temp_beside(path) -> tuple[Path, Path]:
    """(path, temporary path): a hidden name in the same folder (so the rename stays on one
    file system), unique per process; the folder is created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path, path.with_name(f".{path.name}.tmp{os.getpid()}")


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path, fsync: bool = True):
    """``with atomic_path(p) as tmp:`` write the file ``tmp`` (h5py, savefig, ...); on a clean
    exit it is synced (``fsync``) and renamed over ``p``, on an error it is removed and ``p``
    is left as it was. The folder is created; ``tmp`` is in it, so the rename is atomic."""
    path, tmp = temp_beside(path)
    try:
        yield tmp
        if fsync:
            _fsync(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb", fsync: bool = True, **open_kw):
    """``with atomic_write(p, "w") as f:`` an open file (``mode`` and ``open_kw`` as for
    :func:`open`) at a temporary name beside ``p``; renamed over ``p`` as in
    :func:`atomic_path` once closed and synced."""
    with atomic_path(path, fsync=False) as tmp:
        with open(tmp, mode, **open_kw) as f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())


def same_file(a, b) -> bool:
    """Whether two paths name one file: ``os.path.samefile`` when both exist (links, hard
    links), else the resolved paths."""
    a, b = Path(a), Path(b)
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


def check_output(path, inputs=(), name: str = "output", folder: bool = False) -> Path:
    """Refuse an output path before any work: one that names one of ``inputs`` (paths or
    ``None``); for a file, one that is a directory or whose parent is missing, not a
    directory or not writable; for a ``folder`` (created with its parents), one whose
    nearest existing ancestor is a file or not writable. ``name`` says which option it came
    from in the message."""
    p = Path(path)
    where = f"{name} {path}"
    if not str(path).strip():
        raise OutputPathError(f"{name}: empty path")
    for src in inputs:
        if src is not None and str(src) and same_file(p, src):
            raise OutputPathError(f"{where}: is also an input ({src}); writing it would overwrite it")
    if folder:  # created with its parents: the nearest existing ancestor must be a writable folder
        q = p
        while not q.exists() and q != q.parent:
            q = q.parent
        if not q.is_dir():
            raise OutputPathError(f"{where}: {q} exists and is not a directory")
        if not os.access(q, os.W_OK | os.X_OK):
            raise OutputPathError(f"{where}: folder {q} is not writable")
        return p
    if p.is_dir():
        raise OutputPathError(f"{where}: is a directory; give a file name")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.exists():
        raise OutputPathError(f"{where}: folder {parent} does not exist")
    if not parent.is_dir():
        raise OutputPathError(f"{where}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputPathError(f"{where}: folder {parent} is not writable")
    if p.exists() and not os.access(p, os.W_OK):
        raise OutputPathError(f"{where}: file is not writable")
    return p


def not_utf8(path, e: UnicodeDecodeError) -> str:
    """The one-line message for a text file with a byte that is not UTF-8."""
    return f"{path}: not UTF-8 text (byte {e.start}: {e.object[e.start:e.start + 1]!r})"


def read_input_text(path, expected: str, label: str = "", error: type[Exception] = OneLineError) -> str:
    """The UTF-8 text of an input file, or ``error`` with one line naming it (prefixed by
    ``label``, e.g. the option that named it): a folder, a missing file, bytes that are not
    UTF-8, an unreadable file. ``expected`` says what the file should be ("a TOML file")."""
    p = Path(path)
    where = f"{label} {path}" if label else str(path)
    if p.is_dir():
        raise error(f"{where}: is a directory, expected {expected}")
    if not p.is_file():
        raise error(f"{where}: no such file")
    try:
        return p.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(not_utf8(path, e)) from None
    except OSError as e:
        raise error(f"{where}: cannot read ({e.strerror or e})") from None
