"""``jax.jit`` with XLA compiler options chosen per backend; the hook for traces kept on disk.

Compiler options: XLA's CPU backend compiles the grid kernels (:mod:`slicejax.reconstruct`)
to faster *and* quicker-to-build code with LLVM's level-1 pipeline and the classic loop
emitters than with its defaults (``python -m slicejax.study bench``,
studies/bench/README.md has the timings, measured on this
project's 2-core machine). The options are CPU-only, so they are applied only when the
default backend is the CPU; on an accelerator the function is an ordinary ``jax.jit``.

Traces kept between processes: a :class:`backend_jit` made with ``persist=True`` first asks
the installed :class:`TraceStore` (:func:`set_trace_store`) to run the call through a kept
trace, and :func:`persisted` asks it for a kept host value. None is installed by default,
so this module, like the rest of the core, touches no file; the edge installs
:class:`slicejax.io.compiled.ExportStore` (``jax.export`` traces beside the persistent
compilation cache) when it configures JAX (:func:`slicejax.io.compiled.setup_jax`).
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from typing import Any, Protocol

import jax
import numpy as np

__all__ = ["CPU_KERNEL_OPTIONS", "TraceStore", "backend_jit", "device_array", "persisted",
           "set_trace_store"]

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


class TraceStore(Protocol):
    """Where traces and host values are kept between processes: installed by the edge
    (:func:`slicejax.io.compiled.setup_jax`), so that this module stays free of I/O."""

    def call(self, f: backend_jit, args: tuple, kwargs: dict):
        """``f(*args, **kwargs)`` through a kept trace, or None where none applies."""

    def persisted(self, name: str, key: str, build: Callable[[], Any]):
        """``build()``, memoised by ``name`` and ``key``."""


_store: TraceStore | None = None


def set_trace_store(store: TraceStore | None) -> TraceStore | None:
    """Install ``store`` (None: keep nothing); returns the one it replaces."""
    global _store
    old, _store = _store, store
    return old


def persisted(name: str, key: str, build):
    """``build()``, a host value (NumPy arrays, dataclasses), memoised by the installed
    :class:`TraceStore` under ``name`` and ``key``; just ``build()`` where none is."""
    return build() if _store is None else _store.persisted(name, key, build)


class backend_jit:
    """Like ``jax.jit(fun, static_argnames=..., **kw)``, with ``cpu_options`` as compiler
    options on the CPU, and with ``persist=True`` its traces kept by the installed
    :class:`TraceStore` (module docstring) where every argument leaf is an array; other
    calls go to ``fallback`` (default: the jitted function).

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
        if self._persist and _store is not None:
            out = _store.call(self, args, kwargs)
            if out is not None:
                return out
        return (self._fallback or self._jitted())(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self._jitted().lower(*args, **kwargs)
