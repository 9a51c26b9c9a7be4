"""First-order noise propagation through the slices reconstruction (issue 17; docs/uncertainty.md).

Each measured value v_kc (sample k, channel c) carries independent Gaussian noise of standard
deviation sigma_kc = sqrt((rel * v_kc)**2 + floor**2). The reconstruction at a grid point p is a
function out_pc(v); to first order its variance is

    var(out_pc) = sum_k (d out_pc / d v_kc)**2 sigma_kc**2

(channels do not mix: the interpolation and the value transform act per channel). The
Jacobian columns are computed exactly by forward mode, a chunk of samples at a time (one
``jvp`` per sample, vmapped), each column scaled by its sigma, squared and summed inside one
jitted loop so that the dense Jacobian is never held. Held fixed (no gradient): the measured
mask, every index the reconstruction picks and the value transform's offset (the sampler fixed
it from the first batch). With ``interp = "linear"`` and no transform the reconstruction is
linear in the values and the result is the exact variance of the Gaussian output.

Pure JAX; no I/O.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from slicejax.defaults import DEFAULT_INTERP
from slicejax.reconstruct.ongrid import ReconGeometry
from slicejax.reconstruct.ongrid import reconstruct_grid as _grid_kernel
from slicejax.transform import ValueTransform

__all__ = ["noise_sigma", "propagated_std_grid", "propagated_std_grid_coloured", "propagated_std_points",
           "DEFAULT_CHUNK"]

DEFAULT_CHUNK = 8  # samples per vmapped jvp: memory is chunk x the grid's size x 4 bytes


def noise_sigma(values, rel: float, floor: float = 0.0):
    """Per-value noise standard deviation (N, 3): sqrt((rel v)**2 + floor**2), in 1/sr."""
    v = jnp.asarray(values)
    return jnp.sqrt((rel * v) ** 2 + jnp.asarray(floor, v.dtype) ** 2)


def _accumulate(fn, base, ids, sigma, chunk: int):
    """sum_k (J e_k sigma_k)**2 of ``fn(base with values[ids] replaced)``, chunk samples at a time."""
    n = ids.shape[0]
    n_chunks = -(-n // chunk)
    pad = n_chunks * chunk - n
    sig = jnp.concatenate([sigma, jnp.zeros((pad, 3), sigma.dtype)])  # padded columns add 0
    vals = base[ids]

    def g(v):
        return fn(base.at[ids].set(v))

    out0 = jax.eval_shape(g, vals)

    def one(k):
        t = jnp.zeros_like(vals).at[jnp.minimum(k, n - 1)].set(sig[k])
        return jax.jvp(g, (vals,), (t,))[1]

    def body(acc, start):
        cols = jax.vmap(one)(start + jnp.arange(chunk))
        return acc + jnp.sum(cols.astype(jnp.float32) ** 2, axis=0), None

    acc0 = jnp.zeros(out0.shape, jnp.float32)
    acc, _ = jax.lax.scan(body, acc0, jnp.arange(n_chunks) * chunk)
    return jnp.sqrt(acc)


@partial(jax.jit, static_argnames=("interp", "chunk"))
def _std_grid(rg, measured, values, ids, sigma, interp, transform, chunk):
    return _accumulate(lambda v: _grid_kernel(rg, measured, v, interp, transform), values, ids, sigma, chunk)


def propagated_std_grid(rg: ReconGeometry, measured, values, rel: float, floor: float = 0.0,
                        interp: str = DEFAULT_INTERP, transform: ValueTransform | None = None,
                        chunk: int = DEFAULT_CHUNK):
    """Standard deviation of the dense reconstruction (float32, [theta_i, theta_v, phi_i,
    phi_v, 3], 1/sr) under relative noise ``rel`` (and absolute ``floor``, 1/sr) on every
    measured value, by first-order propagation (module docstring).

    Args:
        rg: the placement's geometry on the grid (:func:`slicejax.reconstruct.recon_geometry`).
        measured, values: the sampler state's mask (U,) and values (U, 3).
        rel, floor: the noise model, sigma = sqrt((rel v)**2 + floor**2).
        interp, transform: as :func:`slicejax.reconstruct.reconstruct_grid`.
        chunk: samples per vmapped forward pass (cost: n_measured / chunk passes).
    """
    m = np.asarray(measured)
    ids = jnp.asarray(np.flatnonzero(m), jnp.int32)
    values = jnp.asarray(values)
    sigma = noise_sigma(values[ids], rel, floor)
    return _std_grid(rg, jnp.asarray(m), values, ids, sigma, interp, transform, int(chunk))


@partial(jax.jit, static_argnames=("interp", "chunk"))
def _std_points(pg, measured, values, ids, sigma, interp, transform, chunk):
    from slicejax.reconstruct.pointwise import reconstruct_at

    return _accumulate(lambda v: reconstruct_at(pg, measured, v, interp, transform), values, ids, sigma, chunk)


def propagated_std_points(pg, measured, values, rel: float, floor: float = 0.0,
                          interp: str = DEFAULT_INTERP, transform: ValueTransform | None = None,
                          chunk: int = 64):
    """As :func:`propagated_std_grid` at the query points of a
    :func:`slicejax.reconstruct.pointwise.point_geometry`: (Q, 3)."""
    m = np.asarray(measured)
    ids = jnp.asarray(np.flatnonzero(m), jnp.int32)
    values = jnp.asarray(values)
    sigma = noise_sigma(values[ids], rel, floor)
    return _std_points(pg, jnp.asarray(m), values, ids, sigma, interp, transform, int(chunk))


@partial(jax.jit, static_argnames=("interp",))
def _grid_jvp_batch(rg, measured, values, ids, tangents, interp, transform):
    """Forward derivatives (B, grid) of the grid reconstruction along tangents (B, N, 3) of the measured values."""
    vals = values[ids]

    def g(v):
        return _grid_kernel(rg, measured, values.at[ids].set(v), interp, transform)

    return jax.vmap(lambda t: jax.jvp(g, (vals,), (t,))[1])(tangents)


def propagated_std_grid_coloured(rg: ReconGeometry, measured, values, rel: float, floor: float = 0.0,
                                 interp: str = DEFAULT_INTERP, transform: ValueTransform | None = None,
                                 group: int = 32, seed: int = 0):
    """As :func:`propagated_std_grid`, by compressed columns: random groups of ``group``
    samples share one forward pass, accepted where their influence regions do not overlap
    (then the pass holds each point's single nonzero column) and split in halves otherwise.
    Overlap is detected by a second pass with the j-th member's tangent scaled by 2**j:
    without overlap each point of it is its first pass times an exact power of two (scaling
    by 2**j is exact in floating point), with overlap almost never. Tested equal to the direct
    columns with linear interpolation; with PCHIP 0.2 % of the points differ, on flat stretches
    where PCHIP's slope limiter sits at a kink and the two programs' rounding picks different
    one-sided derivatives (the CLI uses :func:`propagated_std_grid`)."""
    if not 1 <= group <= 32:
        raise ValueError(f"group = {group} must be in 1..32 (the check scales tangents by up to 2**(group - 1))")
    m = np.asarray(measured)
    ids_np = np.flatnonzero(m)
    ids = jnp.asarray(ids_np, jnp.int32)
    values = jnp.asarray(values)
    sigma = np.asarray(noise_sigma(values[ids], rel, floor))
    n = len(ids_np)
    rng = np.random.default_rng(seed)
    order = rng.permutation(n)
    todo = [order[i:i + group] for i in range(0, n, group)]
    acc = None
    mask = jnp.asarray(m)
    per_call = max(1, min(4, (1 << 28) // (8 * int(np.prod(rg_shape(rg))))))  # <= 256 MB of passes
    while todo:
        batch, todo = todo[:per_call], todo[per_call:]
        t = np.zeros((2 * len(batch), n, 3), np.float32)
        for b, members in enumerate(batch):
            t[2 * b, members] = sigma[members]
            t[2 * b + 1, members] = sigma[members] * np.exp2(np.arange(len(members)))[:, None]
        y = np.asarray(_grid_jvp_batch(rg, mask, values, ids, jnp.asarray(t, values.dtype), interp, transform),
                       np.float32)
        for b, members in enumerate(batch):
            a = y[2 * b]
            if len(members) == 1 or _single_columns(a, y[2 * b + 1]):
                acc = a * a if acc is None else acc + a * a
            else:
                h = len(members) // 2
                todo += [members[:h], members[h:]]
    return np.sqrt(acc) if acc is not None else np.zeros(rg_shape(rg), np.float32)


def _single_columns(y1: np.ndarray, y2: np.ndarray) -> bool:
    """Whether every point of ``y2`` is ``y1`` times an exact power of two (zero where it is zero)."""
    nz = y1 != 0
    if np.any(y2[~nz] != 0):
        return False
    mant, _ = np.frexp(y2[nz] / y1[nz])
    return bool(np.all(mant == 0.5))


def rg_shape(rg: ReconGeometry) -> tuple:
    G, N = rg.slices.theta.shape[0], rg.slices.n_phi
    return (G, G, N, N, 3)
