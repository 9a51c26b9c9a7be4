"""Error metrics (pure JAX)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["mre_terms", "mre_percent"]


def mre_terms(ref: Float[Array, "..."], rec: Float[Array, "..."]):
    """Partial sums of the mean relative error: (sum of |ref - rec| / ref over points with
    ref > 0, number of such points, number of points left out because ref <= 0).

    Summed in float32 per block; callers accumulate blocks in float64 on the host or with
    pairwise sums so that 163 M terms lose no precision worth speaking of.
    """
    ok = ref > 0
    rel = jnp.where(ok, jnp.abs(ref - rec) / jnp.where(ok, ref, 1.0), 0.0)
    return rel.sum(), ok.sum(), (~ok).sum()


def mre_percent(ref, rec) -> Float[Array, ""]:
    """Mean relative error in percent over the points whose reference is > 0 (paper Sec. 6.3:
    channels treated separately, all points averaged)."""
    s, n, _ = mre_terms(ref, rec)
    return 100.0 * s / jnp.maximum(n, 1)
