"""High-level host API: simulate an acquisition, reconstruct, score. No file I/O here;
the CLI and the studies put files around these functions."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from slicejax import reconstruct as rec
from slicejax import sampling
from slicejax._jit import device_array, persisted
from slicejax.brdf import BRDF, evaluate
from slicejax.defaults import DEFAULT_INTERP
from slicejax.errors import OneLineError
from slicejax.grid import FULL_GRID, Grid
from slicejax.slices import Placement, SliceStructure, build_structure
from slicejax.transform import TransformSpec, ValueTransform, offset_from

__all__ = [
    "AlgorithmParams",
    "AlgorithmError",
    "MAX_BATCHES",
    "check_algorithm",
    "structure_for",
    "sampler_for",
    "simulate",
    "samples",
    "state_from_samples",
    "reconstruct_grid",
    "prepare_reference",
    "grid_mre",
    "value_transform",
]


@dataclass(frozen=True)
class AlgorithmParams:
    """Algorithm 1's parameters (paper defaults)."""

    k: float = 0.9
    p1: int = 5
    p2: int = 5

    def to_dict(self) -> dict:
        return {"k": self.k, "p1": self.p1, "p2": self.p2}


MAX_BATCHES = 100  # p1 + p2: each batch is a pass over every slice (the paper uses 10)


class AlgorithmError(OneLineError):
    """Algorithm 1's parameters are out of bounds (one line)."""


def check_algorithm(k, p1, p2) -> AlgorithmParams:
    """Algorithm 1's parameters, refused unless k is a number in (0, 1] and p1, p2 are
    integers >= 0 with 1 <= p1 + p2 <= :data:`MAX_BATCHES` (the schedule stays small)."""
    if isinstance(k, bool) or not isinstance(k, (int, float, np.integer, np.floating)):
        raise AlgorithmError(f"k = {str(k)[:40]!r} is not a number")
    if not (math.isfinite(k) and 0 < k <= 1):
        raise AlgorithmError(f"k = {k!r} must be in (0, 1] (the share of n - n0 given to the p1 batches)")
    for name, p in (("p1", p1), ("p2", p2)):
        if isinstance(p, bool) or not isinstance(p, (int, np.integer)):
            raise AlgorithmError(f"{name} = {str(p)[:40]!r} is not an integer")
        if not 0 <= p <= MAX_BATCHES:
            raise AlgorithmError(f"{name} = {p} must be in 0..{MAX_BATCHES} (batches of Algorithm 1)")
    if not 1 <= p1 + p2 <= MAX_BATCHES:
        raise AlgorithmError(f"p1 + p2 = {p1 + p2} must be in 1..{MAX_BATCHES} (batches of Algorithm 1)")
    return AlgorithmParams(float(k), int(p1), int(p2))


@lru_cache(maxsize=8)
def structure_for(placement: Placement) -> SliceStructure:
    """The placement's slice structure (kept on disk beside the traces, :mod:`slicejax._jit`:
    building one costs 0.3 s at the paper's placements)."""
    return persisted("structure", repr(placement), lambda: build_structure(placement))


@lru_cache(maxsize=8)
def _geometry(placement: Placement, batch_cap: int = 0,
              transform: TransformSpec = TransformSpec()) -> sampling.SamplerGeometry:
    return sampling.geometry(structure_for(placement), batch_cap, transform)


@lru_cache(maxsize=4)
def recon_geometry(placement: Placement, grid: Grid) -> rec.ReconGeometry:
    return rec.recon_geometry(structure_for(placement), grid)


def sampler_for(placement: Placement, n: int, algo: AlgorithmParams = AlgorithmParams(),
                transform: TransformSpec = TransformSpec()) -> sampling.Sampler:
    """The sampler of an acquisition of n samples, as :func:`simulate` and the hardware
    runner use it: its geometry's top-k bound covers every scheduled batch. Raises
    BudgetError when n < n0."""
    n0 = structure_for(placement).n0
    targets = sampling.schedule(n, n0, algo.k, algo.p1, algo.p2)
    geom = _geometry(placement, sampling.batch_cap_for(targets, n0), transform)
    return sampling.Sampler(geom, device_array(targets, np.int32), device_array(n, np.int32))


def simulate(brdf: BRDF, n: int, placement: Placement, algo: AlgorithmParams = AlgorithmParams(),
             transform: TransformSpec = TransformSpec()):
    """Adaptive acquisition on a simulated device (measurement = evaluating ``brdf``), its
    decisions taken in the value domain of ``transform``.

    Returns the final :class:`slicejax.sampling.SamplerState`.
    Raises BudgetError when n < n0.
    """
    sampler = sampler_for(placement, n, algo, transform)
    table = device_array(evaluate(brdf, structure_for(placement).dirs))
    return sampling.run_jit(sampler, table)


def samples(structure: SliceStructure, state) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The measured samples of a state in measurement order (batch, then sample id):
    directions (N, 4) degrees, values (N, 3), step (N,)."""
    m = np.asarray(state.measured)
    ids = np.flatnonzero(m)
    step = np.asarray(state.step_of)[ids]
    order = np.lexsort((ids, step))
    ids = ids[order]
    return structure.dirs[ids], np.asarray(state.values)[ids], step[order]


def state_from_samples(structure: SliceStructure, directions, values):
    """(measured mask, values table) of a structure from a measurement table. Raises
    ValueError naming the first direction that is not a position of the structure."""
    ids = structure.sample_ids(directions)
    bad = np.flatnonzero(ids < 0)
    if len(bad):
        d = np.asarray(directions)[bad[0]]
        raise ValueError(
            f"sample {bad[0]} at {tuple(float(x) for x in d)} deg is not on the slices of "
            f"placement e_s={structure.placement.e_s:g}, a_s={structure.placement.a_s:g}"
        )
    U = structure.n_samples
    measured = np.zeros(U, bool)
    measured[ids] = True
    vals = np.zeros((U, 3), np.float32)
    vals[ids] = np.asarray(values, np.float32)
    return device_array(measured), device_array(vals)


def value_transform(spec: TransformSpec, state=None, *, values=None, first=None) -> ValueTransform | None:
    """The transform of ``spec`` with the offset the sampler fixed: a sampler state's own
    (``state``), or recomputed from a measurement table's first batch (``values`` (U, 3)
    and ``first``, a mask of the intersections over them), in the values' dtype as the
    sampler computed it. None for the identity."""
    if spec.kind == "none":
        return None
    if state is not None:
        return ValueTransform(state.offset, spec.kind)
    v = np.asarray(values)
    return ValueTransform(offset_from(device_array(v), device_array(np.asarray(first, bool)), spec.rel),
                          spec.kind)


def reconstruct_grid(placement: Placement, measured, values, grid: Grid = FULL_GRID,
                     interp: str = DEFAULT_INTERP, transform: ValueTransform | None = None) -> np.ndarray:
    """Dense reconstruction on the grid, float32 [theta_i, theta_v, phi_i, phi_v, 3]."""
    rg = recon_geometry(placement, grid)
    return np.asarray(rec.reconstruct_grid_jit(rg, measured, values, interp, transform), np.float32)


def prepare_reference(placement: Placement, ref, grid: Grid = FULL_GRID) -> rec.PreparedReference:
    """The reference reordered once for :func:`grid_mre` with this placement and grid."""
    return rec.prepare_reference(recon_geometry(placement, grid), ref)


def grid_mre(placement: Placement, measured, values, ref, grid: Grid = FULL_GRID,
             interp: str = DEFAULT_INTERP, transform: ValueTransform | None = None) -> tuple[float, int]:
    """(MRE in percent, points left out) of the reconstruction against ``ref``: the reference
    grid, or the same from :func:`prepare_reference` for this placement and grid (to score
    several acquisitions against one reference without reordering it each time)."""
    rg = recon_geometry(placement, grid)
    terms = rec.grid_mre_jit(rg, measured, values, rec.prepare_reference(rg, ref), interp, transform)
    return rec.mre_from_terms(terms)
