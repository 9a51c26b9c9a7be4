"""The BRDF protocol shared by analytic models and measured data.

A BRDF is an `equinox.Module` (a PyTree) whose `__call__` takes ONE direction pair
`dirs = [theta_i, phi_i, theta_v, phi_v]` in radians and returns the RGB value in 1/sr
(no cosine factor). Batch with `jax.vmap`; stack materials of the same structure into
one PyTree and vmap across them.

Conventions (docs/conventions.md): local frame n = z, tangent x (phi = 0, the anisotropy axis),
bitangent y; theta from n, phi from x counter-clockwise; both directions point away
from the surface.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from slicejax._jit import backend_jit


def sph_to_vec(theta: Float[Array, ""], phi: Float[Array, ""]) -> Float[Array, "3"]:
    """Unit vector of a direction given in radians."""
    st = jnp.sin(theta)
    return jnp.stack([st * jnp.cos(phi), st * jnp.sin(phi), jnp.cos(theta)])


def local_vectors(
    dirs: Float[Array, "4"], gamma: Float[Array, ""] | float = 0.0
) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """Light and view unit vectors of a direction pair (radians), in the frame of a
    material whose anisotropy axis is rotated by `gamma` (radians) from x."""
    ti, pi, tv, pv = dirs[0], dirs[1], dirs[2], dirs[3]
    return sph_to_vec(ti, pi - gamma), sph_to_vec(tv, pv - gamma)


class BRDF(eqx.Module):
    """Base class: `brdf(dirs) -> rgb`, dirs in radians, rgb in 1/sr."""

    def __call__(self, dirs: Float[Array, "4"]) -> Float[Array, "3"]:  # pragma: no cover
        raise NotImplementedError


def _eval_batch(brdf: BRDF, dirs_deg: Float[Array, "n 4"]) -> Float[Array, "n 3"]:
    # Batch axis last: the model's per-channel (3,) values then batch to (3, n) arrays, and
    # XLA's CPU loops vectorise over n rather than over 3 channels.
    rgb = jax.vmap(brdf, in_axes=1, out_axes=1)(jnp.deg2rad(dirs_deg.T))
    return rgb.T


# models whose leaves are all arrays keep their trace on disk; others (static fields that
# are not arrays) go through equinox's filtered jit
_eval_batch_deg = backend_jit(_eval_batch, cpu_options={}, persist=True, fallback=eqx.filter_jit(_eval_batch))


def evaluate(brdf: BRDF, dirs_deg, chunk: int = 1 << 20) -> np.ndarray:
    """Host helper: values (N, 3) at direction pairs given in DEGREES (N, 4), chunked
    so memory stays bounded. Chunks have one fixed size to avoid recompiles.

    The directions are converted once to the working dtype (float32 unless x64 is enabled;
    a no-op for such input) and to radians on the device; the chunks are of equal size, so
    the last one is padded by less than 1024 pairs; chunk k + 1 is dispatched before chunk
    k is copied back, so the device never waits for the host.
    """
    dtype = np.dtype(jnp.zeros(()).dtype)  # float64 when x64 is enabled, else float32
    dirs = np.asarray(dirs_deg).reshape(-1, 4)
    if dirs.dtype == np.float64 and dtype != np.float64 and np.abs(dirs[:, [1, 3]]).max(initial=0) >= 360.0:
        # azimuths folded in float64 first: float32 keeps no digit of 1e10 mod 360
        dirs = dirs.copy()
        dirs[:, [1, 3]] = np.mod(dirs[:, [1, 3]], 360.0)
    if dirs.dtype != dtype:
        dirs = dirs.astype(dtype)
    n = dirs.shape[0]
    out = np.empty((n, 3), dtype)
    # equal chunks (a multiple of 1024): padding the last of fixed-size chunks could cost
    # up to a whole extra chunk; the chunk size depends on n only, so the many equal calls
    # of a tabulation compile once
    k = max(-(-n // max(chunk, 1)), 1)  # number of chunks
    size = -(-max(-(-n // k), 1) // 1024) * 1024  # their equal share, up to a multiple of 1024
    pending = None
    for s in range(0, n, size):
        block = dirs[s : s + size]
        m = block.shape[0]
        if m < size:
            block = np.pad(block, ((0, size - m), (0, 0)))
        vals = _eval_batch_deg(brdf, block)  # asynchronous
        if pending is not None:
            ps, pm, pv = pending
            out[ps : ps + pm] = np.asarray(pv)[:pm]
        pending = (s, m, vals)
    if pending is not None:
        ps, pm, pv = pending
        out[ps : ps + pm] = np.asarray(pv)[:pm]
    return out
