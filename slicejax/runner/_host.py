"""The sampler stepped from a host loop, as the hardware runner (:mod:`slicejax.runner.acquire`)
and the plan's estimate (:mod:`slicejax.runner.plan`) both drive it: below both, so neither
imports the other for it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from slicejax import sampling
from slicejax.pipeline import AlgorithmParams, sampler_for, structure_for
from slicejax.slices import Placement
from slicejax.transform import TransformSpec

__all__ = ["HostSampler"]

_step_jit = jax.jit(sampling.Sampler.step)
_done_jit = jax.jit(sampling.Sampler.done)  # one compile instead of one per primitive


class HostSampler:
    """A :class:`slicejax.sampling.Sampler` and its state, stepped with device readings.

    Args:
        placement: slice placement.
        algo: Algorithm 1's parameters.
        n: sample budget.
        transform: the value transform of the decisions (its offset is fixed by the first
            batch, so a replay of the journal decides the same).
    """

    def __init__(self, placement: Placement, algo: AlgorithmParams, n: int,
                 transform: TransformSpec = TransformSpec()):
        self.structure = structure_for(placement)
        self.sampler = sampler_for(placement, n, algo, transform)
        self.n = int(n)
        self.state = self.sampler.init()
        self.max_batches = self.sampler.max_batches

    @property
    def dtype(self) -> str:
        return str(self.state.values.dtype)

    @property
    def batch(self) -> int:
        """Index of the pending batch (0 = the intersections)."""
        return int(self.state.it)

    @property
    def done(self) -> bool:
        return bool(_done_jit(self.sampler, self.state))

    @property
    def exhausted(self) -> bool:
        return bool(self.state.exhausted)

    @property
    def measured(self) -> int:
        return int(np.asarray(self.state.measured).sum())

    def pending_ids(self) -> np.ndarray:
        return np.flatnonzero(np.asarray(self.state.pending))

    def absorb(self, ids, values) -> None:
        """Hand the values (B, 3) measured at the pending samples ``ids`` to ``step``."""
        ids = np.asarray(ids, np.int64)
        if not np.array_equal(np.sort(ids), self.pending_ids()):
            raise RuntimeError("absorb() needs exactly the pending samples")
        table = np.zeros((self.structure.n_samples, 3), self.dtype)
        table[ids] = np.asarray(values, np.float64)
        self.state = _step_jit(self.sampler, self.state, jnp.asarray(table))
