"""The BRDF protocol shared by analytic models and measured data.

A BRDF is an `equinox.Module` (a PyTree) whose `__call__` takes ONE direction pair
`dirs = [theta_i, phi_i, theta_v, phi_v]` in radians and returns the RGB value in 1/sr
(no cosine factor). Batch with `jax.vmap`; stack materials of the same structure into
one PyTree and vmap across them.

Conventions (models.md): local frame n = z, tangent x (phi = 0, the anisotropy axis),
bitangent y; theta from n, phi from x counter-clockwise; both directions point away
from the surface.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float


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


@eqx.filter_jit
def _eval_batch(brdf: BRDF, dirs_rad: Float[Array, "n 4"]) -> Float[Array, "n 3"]:
    return jax.vmap(brdf)(dirs_rad)


def evaluate(brdf: BRDF, dirs_deg, chunk: int = 1 << 20) -> np.ndarray:
    """Host helper: values (N, 3) at direction pairs given in DEGREES (N, 4), chunked
    so memory stays bounded. Chunks are padded to a fixed size to avoid recompiles."""
    dirs = np.asarray(dirs_deg, dtype=np.float64).reshape(-1, 4)
    n = dirs.shape[0]
    dtype = jnp.zeros(()).dtype  # float64 when x64 is enabled, else float32
    out = np.empty((n, 3), dtype=np.float64 if dtype == jnp.float64 else np.float32)
    size = min(chunk, max(n, 1))
    for s in range(0, n, size):
        block = dirs[s : s + size]
        m = block.shape[0]
        if m < size:
            block = np.concatenate([block, np.zeros((size - m, 4))], axis=0)
        vals = _eval_batch(brdf, jnp.asarray(np.deg2rad(block), dtype=dtype))
        out[s : s + m] = np.asarray(vals)[:m]
    return out
