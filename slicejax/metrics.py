"""Error metrics: the paper's mean relative error and a robust companion (pure JAX, with
NumPy twins for the host-side baselines; the tests check they agree).

* MRE (paper Sec. 6.3): mean over grid values with ref > 0 of |rec - ref| / ref, channels
  separately. It is the headline, comparable with the paper, but it explodes where the
  reference is near zero (dark grazing regions of measured files).
* log-RMSE: the root mean square over all grid values of ln(1 + rec cos theta_i) -
  ln(1 + ref cos theta_i), f in 1/sr. Relative where f cos theta_i >> 1 (highlights),
  absolute where it is << 1 (dark values), so near-zero references cannot dominate it; the
  cosine weights what a rendering sees. 0 is exact; 0.01 is about a 1 % error on the bright
  values.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["mre_terms", "mre_percent", "log_rmse_terms", "log_rmse_terms_np", "log_rmse"]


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


def log_rmse_terms(ref, rec, cos_theta_i):
    """(sum of squared log differences, number of values) of ``ref`` and ``rec`` whose
    leading axis is theta_i with cosines ``cos_theta_i`` (values (T, ...))."""
    c = jnp.reshape(cos_theta_i, (-1,) + (1,) * (ref.ndim - 1))
    d = jnp.log1p(jnp.maximum(rec, 0.0) * c) - jnp.log1p(jnp.maximum(ref, 0.0) * c)
    return jnp.sum(d * d), d.size


def log_rmse_terms_np(ref: np.ndarray, rec: np.ndarray, cos_theta_i) -> tuple[float, int]:
    """NumPy twin of :func:`log_rmse_terms` (float64 accumulation)."""
    c = np.reshape(np.asarray(cos_theta_i, np.float64), (-1,) + (1,) * (ref.ndim - 1))
    d = np.log1p(np.maximum(rec, 0.0) * c) - np.log1p(np.maximum(ref, 0.0) * c)
    return float(np.sum(d.astype(np.float64) ** 2)), int(d.size)


@jax.jit
def _slab_sums(ref, rec, cos):
    # per theta_i slab in the array's precision; the slabs are added in float64 on the host
    ref, rec = ref.reshape(ref.shape[0], -1), rec.reshape(rec.shape[0], -1)
    d = jnp.log1p(jnp.maximum(rec, 0.0) * cos[:, None]) - jnp.log1p(jnp.maximum(ref, 0.0) * cos[:, None])
    return jnp.sum(d * d, axis=1)


def log_rmse(ref, rec, theta_i_deg) -> float:
    """log-RMSE of a reconstruction on a grid [theta_i, ...] (NumPy or JAX arrays)."""
    from slicejax._jit import device_array

    cos = np.cos(np.radians(np.asarray(theta_i_deg, np.float64)))
    ref, rec = (x if isinstance(x, jax.Array) else device_array(np.asarray(x)) for x in (ref, rec))
    s = np.asarray(_slab_sums(ref, rec, jnp.asarray(cos, ref.dtype)), np.float64).sum()
    return float(np.sqrt(s / max(ref.size, 1)))
