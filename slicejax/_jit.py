"""``jax.jit`` with XLA compiler options chosen per backend.

XLA's CPU backend compiles the grid kernels (:mod:`slicejax.reconstruct`) to faster *and*
quicker-to-build code with LLVM's level-1 pipeline and the classic loop emitters than with
its defaults (``python -m slicejax.study bench``, studies/bench/README.md: reconstruction +
MRE 0.46 -> 0.30 s, compile 4.6 -> 2.4 s on this project's 2-core machine). The options are
CPU-only, so they are applied only when the default backend is the CPU; on an accelerator
the function is an ordinary ``jax.jit``.
"""

from __future__ import annotations

import functools

import jax

__all__ = ["CPU_KERNEL_OPTIONS", "backend_jit"]

CPU_KERNEL_OPTIONS = {
    "xla_backend_optimization_level": 1,
    "xla_cpu_use_fusion_emitters": False,
}


class backend_jit:
    """Like ``jax.jit(fun, **kw)``, with ``cpu_options`` as compiler options on the CPU.

    The jitted function is created at first use, once per default backend, so importing a
    module that defines one initialises no backend. ``lower`` and ``eval_shape`` work as on
    a jitted function.
    """

    def __init__(self, fun, cpu_options=CPU_KERNEL_OPTIONS, **jit_kwargs):
        functools.update_wrapper(self, fun)
        self._fun = fun
        self._options = dict(cpu_options)
        self._kw = jit_kwargs
        self._jits: dict = {}

    def _jitted(self):
        backend = jax.default_backend()
        f = self._jits.get(backend)
        if f is None:
            opts = self._options if backend == "cpu" else None
            f = self._jits[backend] = jax.jit(self._fun, compiler_options=opts, **self._kw)
        return f

    def __call__(self, *args, **kwargs):
        return self._jitted()(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self._jitted().lower(*args, **kwargs)

    def eval_shape(self, *args, **kwargs):
        return self._jitted().eval_shape(*args, **kwargs)
