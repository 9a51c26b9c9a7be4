"""slicejax's on-disk caches, all behind one object: :class:`Cache`.

Location: ``$SLICEJAX_CACHE`` (default ``$XDG_CACHE_HOME/slicejax``, else ``~/.cache/slicejax``). Every entry is a file named
by a namespace (its folder) and a key (a tuple of parts joined by ``-``, plus an
extension); the cache composes the name, so a reader and a writer cannot disagree on it.
Namespaces in use:

* ``reference``: dense reference tabulations and their prepared, kernel-layout copies
  (:mod:`slicejax.io.reference`);
* ``jax``: JAX's persistent compilation cache (written by JAX itself; moved with
  ``SLICEJAX_JAX_CACHE``), holding ``slicejax-export/<code version>/`` with the traces and
  host values of :mod:`slicejax.io.compiled` (a :class:`Cache` rooted there);
* ``capacity``: ``placement_capacity.json`` at the top (the study report's cost model).

Entries are written atomically (:func:`slicejax.io.files.atomic_path`); a read-only or
full cache makes :meth:`Cache.put` a no-op (the value is computed again next time), and a
missing, partial or unreadable entry reads as ``None``.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path

from slicejax.io.files import atomic_path

__all__ = ["Cache", "Entry", "cache", "cache_dir"]

# namespaces whose files predate the namespace folders (their entries stay valid)
_FOLDERS = {"capacity": ""}


def cache_dir() -> Path:
    """The cache's root: ``$SLICEJAX_CACHE``, else ``$XDG_CACHE_HOME/slicejax``, else
    ``~/.cache/slicejax`` (the XDG base-directory rule, three lines that need no dependency)."""
    if os.environ.get("SLICEJAX_CACHE"):
        return Path(os.environ["SLICEJAX_CACHE"])
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg and Path(xdg).is_absolute() else Path.home() / ".cache"
    return base / "slicejax"


def cache() -> Cache:
    """The cache at :func:`cache_dir` (read from the environment at each call)."""
    return Cache(cache_dir())


@dataclass(frozen=True)
class Entry:
    """One cached file: its namespace, file name, size in bytes and path."""

    namespace: str
    name: str
    size: int
    path: Path


@dataclass(frozen=True)
class Cache:
    """Namespaced files under ``root``."""

    root: Path

    def folder(self, namespace: str) -> Path:
        return self.root / _FOLDERS.get(namespace, namespace)

    def path(self, namespace: str, *key: str, ext: str = "") -> Path:
        """The file of ``key`` in ``namespace``: ``<folder>/<key parts joined by '-'><ext>``."""
        if not key:
            raise ValueError("a cache key has at least one part")
        return self.folder(namespace) / ("-".join(map(str, key)) + ext)

    def get(self, namespace: str, *key: str, ext: str = "") -> bytes | None:
        """The bytes stored under ``key``, or None when there are none (or unreadable)."""
        try:
            return self.path(namespace, *key, ext=ext).read_bytes()
        except OSError:
            return None

    def put(self, namespace: str, *key: str, data: bytes, ext: str = "") -> Path | None:
        """Store ``data`` under ``key`` atomically; None where the cache cannot be written."""
        try:
            with self.writing(namespace, *key, ext=ext) as tmp:
                tmp.write_bytes(data)
        except OSError:
            return None  # a read-only cache: compute again next time
        return self.path(namespace, *key, ext=ext)

    @contextlib.contextmanager
    def writing(self, namespace: str, *key: str, ext: str = ""):
        """``with cache.writing(ns, *key, ext=".h5") as tmp:`` write the file ``tmp``; it
        becomes the entry on a clean exit (:func:`slicejax.io.files.atomic_path`)."""
        with atomic_path(self.path(namespace, *key, ext=ext)) as tmp:
            yield tmp

    def list(self, namespace: str | None = None) -> list[Entry]:
        """The entries (files, temporary ones left out), of one namespace or of all: every
        file under ``root`` is in the namespace of its top folder, or ``capacity`` at the top."""
        top = next(k for k, v in _FOLDERS.items() if v == "")  # the namespace of top-level files
        out = []
        base = self.root if namespace is None else self.folder(namespace)
        files = _walk(base, recursive=namespace is None or base != self.root)
        for p in sorted(files):
            if p.name.startswith(".") or not p.is_file():
                continue
            rel = p.relative_to(self.root).parts
            ns = top if len(rel) == 1 else rel[0]
            if namespace is not None and ns != namespace:
                continue
            try:
                size = p.stat().st_size
            except OSError:  # removed meanwhile
                continue
            out.append(Entry(ns, p.relative_to(self.folder(ns)).as_posix(), size, p))
        return out

    def size(self, namespace: str | None = None) -> int:
        """Bytes held, by one namespace or by all."""
        return sum(e.size for e in self.list(namespace))


def _walk(base: Path, recursive: bool) -> list[Path]:
    """Files under ``base``; folders another process removes meanwhile are skipped (os.walk
    ignores them, where Path.rglob raises)."""
    out = []
    for folder, dirs, names in os.walk(base):
        out += [Path(folder) / n for n in names]
        if not recursive:
            break
    return out
