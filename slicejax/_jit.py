"""``jax.jit`` with XLA compiler options chosen per backend, and traces kept on disk.

Compiler options: XLA's CPU backend compiles the grid kernels (:mod:`slicejax.reconstruct`)
to faster *and* quicker-to-build code with LLVM's level-1 pipeline and the classic loop
emitters than with its defaults (``python -m slicejax.study bench``,
studies/bench/README.md has the timings, measured on this
project's 2-core machine). The options are CPU-only, so they are applied only when the
default backend is the CPU; on an accelerator the function is an ordinary ``jax.jit``.

Traces on disk: JAX's persistent compilation cache saves the compilation, but every process
still traces and lowers the Python function before it can look the executable up (1.1 s for
the grid kernel). With ``persist=True`` and the persistent cache configured (the CLI does,
:func:`slicejax.cli._setup_jax`), the first call with a given signature also exports the
lowered function (``jax.export``) to ``<compilation cache>/slicejax-export/``; later
processes deserialize it instead of tracing. The folder is named by a hash of slicejax's
source files and the JAX/jaxlib/equinox versions, the file by a hash of the backend, the
compiler options, the static arguments and the argument tree, shapes and dtypes: everything
the trace depends on. :func:`persisted` keeps host values (the slice structure) there too.
Set ``SLICEJAX_EXPORT_CACHE=0`` to trace every time.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import os
import pickle
from pathlib import Path

import jax
import numpy as np

from slicejax.io.files import temp_beside

__all__ = ["CPU_KERNEL_OPTIONS", "backend_jit", "export_dir", "device_array", "persisted"]

CPU_KERNEL_OPTIONS = {
    "xla_backend_optimization_level": 1,
    "xla_cpu_use_fusion_emitters": False,
}


def device_array(x, dtype=None) -> jax.Array:
    """A host array (or scalar) on the default device, converted on the host first.

    ``jnp.asarray`` of a NumPy array compiles (or loads from the persistent cache) a small
    copy or conversion kernel per shape and dtype, 5-10 ms each at a process's start;
    ``jax.device_put`` of an array already in its final dtype does not. Device arrays are
    returned as they are (converted if ``dtype`` says so).
    """
    if isinstance(x, jax.Array):
        return x if dtype is None or x.dtype == dtype else x.astype(dtype)
    a = np.asarray(x)
    a = a.astype(jax.dtypes.canonicalize_dtype(dtype or a.dtype), copy=False)
    return jax.device_put(a)


@functools.lru_cache(maxsize=1)
def _code_version() -> str:
    import equinox
    import jaxlib

    h = hashlib.sha256(f"{jax.__version__}-{jaxlib.__version__}-{equinox.__version__}".encode())
    root = Path(__file__).parent
    for p in sorted(root.rglob("*.py")):
        h.update(p.relative_to(root).as_posix().encode())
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
        _prune(root)
    return here


def _prune(root: Path) -> None:
    """Delete the trace files of other code versions (they can never match again)."""
    for old in root.glob("*/*.pkl"):
        try:
            old.unlink()
            old.parent.rmdir()
        except OSError:
            pass  # in use by another process, or not empty yet


def _write_atomic(path: Path, data: bytes) -> None:
    try:
        path, tmp = temp_beside(path)
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only cache: compute again next time


def persisted(name: str, key: str, build):
    """``build()``, a host value (NumPy arrays, dataclasses), memoised on disk beside the
    traces (so keyed by slicejax's code version too) and by ``key``; just ``build()`` where
    traces are not kept (:func:`export_dir`)."""
    d = export_dir()
    if d is None:
        return build()
    path = d / f"{name}-{hashlib.sha256(repr(key).encode()).hexdigest()[:32]}.pkl"
    try:
        return pickle.loads(path.read_bytes())
    except Exception:  # missing, partial or unreadable: build it again
        pass
    value = build()
    _write_atomic(path, pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL))
    return value


class backend_jit:
    """Like ``jax.jit(fun, static_argnames=..., **kw)``, with ``cpu_options`` as compiler
    options on the CPU, and with ``persist=True`` its traces kept on disk (module docstring)
    where every argument leaf is an array; other calls go to ``fallback`` (default: the
    jitted function).

    The jitted function is created at first use, once per default backend, so importing a
    module that defines one initialises no backend. ``lower`` works as on a jitted function
    (and always traces).
    """

    def __init__(self, fun, cpu_options=CPU_KERNEL_OPTIONS, static_argnames=(), persist=False,
                 fallback=None, **jit_kwargs):
        functools.update_wrapper(self, fun)
        self._fun = fun
        self._options = dict(cpu_options)
        self._static = tuple(static_argnames)
        self._kw = dict(jit_kwargs, static_argnames=self._static)
        self._persist = persist
        self._fallback = fallback
        self._sig = inspect.signature(fun)
        self._jits: dict = {}
        self._exported: dict = {}

    def _compiler_options(self):
        return self._options if jax.default_backend() == "cpu" else None

    def _jitted(self):
        backend = jax.default_backend()
        f = self._jits.get(backend)
        if f is None:
            f = self._jits[backend] = jax.jit(self._fun, compiler_options=self._compiler_options(),
                                              **self._kw)
        return f

    def __call__(self, *args, **kwargs):
        d = export_dir() if self._persist else None
        if d is not None:
            out = self._call_persisted(d, args, kwargs)
            if out is not None:
                return out
        return (self._fallback or self._jitted())(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self._jitted().lower(*args, **kwargs)

    def _call_persisted(self, d: Path, args, kwargs):
        """The call through an exported trace; None where one does not apply (arguments
        that are not all concrete arrays)."""
        bound = self._sig.bind(*args, **kwargs)
        bound.apply_defaults()
        static = {k: v for k, v in bound.arguments.items() if k in self._static}
        dynamic = {k: v for k, v in bound.arguments.items() if k not in self._static}
        leaves, tree = jax.tree.flatten(dynamic)
        if not all(isinstance(x, (jax.Array, np.ndarray)) and not isinstance(x, jax.core.Tracer)
                   for x in leaves):
            return None  # inside another transformation, or not all arrays
        avals = [(tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False))) for x in leaves]
        backend = jax.default_backend()
        sig = repr((self._fun.__module__, self._fun.__qualname__, sorted(static.items()), str(tree),
                    avals, backend, sorted((self._compiler_options() or {}).items())))
        key = hashlib.sha256(sig.encode()).hexdigest()[:32]
        hit = self._exported.get(key)
        if hit is None:
            hit = self._exported[key] = self._load_or_export(d / f"{self._fun.__name__}-{key}.pkl",
                                                             static, tree, leaves)
        call, out_tree = hit
        return jax.tree.unflatten(out_tree, call(*leaves))

    def _load_or_export(self, path: Path, static, tree, leaves):
        from jax import export

        try:
            blob = pickle.loads(path.read_bytes())
            exp = export.deserialize(bytearray(blob["exported"]))
            out_tree = blob["out_tree"]
        except Exception:  # missing, partial or from another version: export again
            holder = {}

            def flat(*xs):
                out = self._fun(**jax.tree.unflatten(tree, xs), **static)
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
                _write_atomic(path, blob)
        return jax.jit(exp.call, compiler_options=self._compiler_options()), out_tree
