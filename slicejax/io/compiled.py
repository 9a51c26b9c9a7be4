"""Compiled code kept between processes: JAX's persistent compilation cache and the traces
and host values of :mod:`slicejax._jit`, installed by :func:`setup_jax` (the CLIs call it).

JAX's persistent compilation cache saves the compilation, but every process still traces
and lowers the Python function before it can look the executable up (1.1 s for the grid
kernel). :class:`ExportStore` therefore also exports the lowered function of a
``backend_jit(..., persist=True)`` at its first call with a given signature (``jax.export``)
to ``<compilation cache>/slicejax-export/``; later processes deserialize it instead of
tracing. The folder is named by a hash of slicejax's source files and the JAX/jaxlib/equinox
versions, the file by a hash of the backend, the compiler options, the static arguments and
the argument tree, shapes and dtypes: everything the trace depends on.
:func:`slicejax._jit.persisted` keeps host values (the slice structure) there too. Set
``SLICEJAX_EXPORT_CACHE=0`` to trace every time.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
from pathlib import Path

import jax
import numpy as np

from slicejax import _jit
from slicejax.io.cache import Cache, cache_dir

__all__ = ["ExportStore", "export_dir", "release_compiled", "setup_jax"]

_PACKAGE = Path(__file__).resolve().parents[1]  # slicejax/


def setup_jax() -> None:
    """Persistent compilation cache (``$SLICEJAX_JAX_CACHE``, default the cache's ``jax``
    folder) so a second process recompiles nothing, and traces kept beside it."""
    d = os.environ.get("SLICEJAX_JAX_CACHE", str(cache_dir() / "jax"))
    try:
        jax.config.update("jax_compilation_cache_dir", d)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    except (AttributeError, ValueError):  # older jax without these options
        pass
    if not isinstance(_jit._store, ExportStore):
        _jit.set_trace_store(ExportStore())


def _map_count() -> tuple[int, int] | None:
    """(memory mappings of this process, the kernel's limit), or None where unknown (not Linux)."""
    try:
        with open("/proc/self/maps", "rb") as f:
            n = f.read().count(b"\n")
        with open("/proc/sys/vm/max_map_count") as f:
            return n, int(f.read())
    except (OSError, ValueError):
        return None


def release_compiled(fraction: float = 0.5) -> bool:
    """Drop JAX's compiled executables (``jax.clear_caches``) once this process holds more
    than ``fraction`` of the kernel's memory-mapping limit; True where it did.

    Every executable XLA's CPU backend compiles keeps about three memory mappings for the
    life of the process, and at ``vm.max_map_count`` (65,530 by default: some 20,000
    executables) the next compilation aborts the process. A long process that compiles many
    shapes (a study, the test suite) calls this between units of work; what it drops is
    compiled again on next use, from the persistent compilation cache where that is on.
    """
    counts = _map_count()
    if counts is None or counts[0] <= fraction * counts[1]:
        return False
    jax.clear_caches()
    return True


@functools.lru_cache(maxsize=1)
def _code_version() -> str:
    import equinox
    import jaxlib

    h = hashlib.sha256(f"{jax.__version__}-{jaxlib.__version__}-{equinox.__version__}".encode())
    for p in sorted(_PACKAGE.rglob("*.py")):
        h.update(p.relative_to(_PACKAGE).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def export_dir() -> Path | None:
    """Where traces are kept, or None (no persistent compilation cache, or disabled): one
    folder per code version; the first use of a new one deletes the others' files."""
    if os.environ.get("SLICEJAX_EXPORT_CACHE", "1") == "0":
        return None
    d = jax.config.jax_compilation_cache_dir
    if not d:
        return None
    root = Path(d) / "slicejax-export"
    here = root / _code_version()[:16]
    if not here.is_dir():
        _prune(Cache(root), here.name)
    return here


def _prune(store: Cache, keep: str) -> None:
    """Delete the trace files of other code versions (they can never match again)."""
    for e in store.list():
        if e.namespace != keep and e.name.endswith(".pkl"):
            try:
                e.path.unlink()
                e.path.parent.rmdir()
            except OSError:
                pass  # in use by another process, or not empty yet


def _hashed(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:32]


class ExportStore:
    """The :class:`slicejax._jit.TraceStore` that keeps traces and host values as pickles
    in :func:`export_dir` (a :class:`Cache` whose namespace is the code version)."""

    @staticmethod
    def _where() -> tuple[Cache, str] | None:
        d = export_dir()
        return None if d is None else (Cache(d.parent), d.name)

    def persisted(self, name: str, key: str, build):
        where = self._where()
        if where is None:
            return build()
        store, ns = where
        blob = store.get(ns, name, _hashed(repr(key)), ext=".pkl")
        if blob is not None:
            try:
                return pickle.loads(blob)
            except Exception:  # partial or unreadable: build it again
                pass
        value = build()
        store.put(ns, name, _hashed(repr(key)), data=pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL),
                  ext=".pkl")
        return value

    def call(self, f: _jit.backend_jit, args, kwargs):
        """The call through an exported trace; None where one does not apply (no export
        folder, or arguments that are not all concrete arrays)."""
        where = self._where()
        if where is None:
            return None
        bound = f._sig.bind(*args, **kwargs)
        bound.apply_defaults()
        static = {k: v for k, v in bound.arguments.items() if k in f._static}
        dynamic = {k: v for k, v in bound.arguments.items() if k not in f._static}
        leaves, tree = jax.tree.flatten(dynamic)
        if not all(isinstance(x, (jax.Array, np.ndarray)) and not isinstance(x, jax.core.Tracer)
                   for x in leaves):
            return None  # inside another transformation, or not all arrays
        avals = [(tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False))) for x in leaves]
        backend = jax.default_backend()
        sig = repr((f._fun.__module__, f._fun.__qualname__, sorted(static.items()), str(tree),
                    avals, backend, sorted((f._compiler_options() or {}).items())))
        key = _hashed(sig)
        hit = f._exported.get(key)
        if hit is None:
            hit = f._exported[key] = self._load_or_export(f, where, key, static, tree, leaves)
        call, out_tree = hit
        return jax.tree.unflatten(out_tree, call(*leaves))

    @staticmethod
    def _load_or_export(f: _jit.backend_jit, where, key: str, static, tree, leaves):
        from jax import export

        store, ns = where
        name = f._fun.__name__
        try:
            blob = pickle.loads(store.get(ns, name, key, ext=".pkl"))
            exp = export.deserialize(bytearray(blob["exported"]))
            out_tree = blob["out_tree"]
        except Exception:  # missing, partial or from another version: export again
            holder = {}

            def flat(*xs):
                out = f._fun(**jax.tree.unflatten(tree, xs), **static)
                flat_out, holder["out_tree"] = jax.tree.flatten(out)
                return flat_out

            specs = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
            exp = export.export(jax.jit(flat), platforms=[jax.default_backend()])(*specs)
            out_tree = holder["out_tree"]
            try:
                blob = pickle.dumps({"exported": exp.serialize(), "out_tree": out_tree})
            except ImportError:  # no flatbuffers: the trace stays in this process
                blob = None
            if blob is not None:
                store.put(ns, name, key, data=blob, ext=".pkl")
        return jax.jit(exp.call, compiler_options=f._compiler_options()), out_tree
