"""Error metrics: the paper's mean relative error and a robust companion (pure JAX, with
NumPy twins for the host-side baselines; the tests check they agree). Every MRE in slicejax
is computed here, except the reconstruction kernel's fused one (``slicejax.reconstruct``),
which scores the same definition without storing the reconstruction.

* MRE (paper Sec. 6.3): mean over grid values with ref > 0 of |rec - ref| / ref, channels
  separately. It is the headline, comparable with the paper, but it explodes where the
  reference is near zero (dark grazing regions of measured files).
* log-RMSE: the root mean square over all grid values of ln(1 + rec cos theta_i) -
  ln(1 + ref cos theta_i), f in 1/sr. Relative where f cos theta_i >> 1 (highlights),
  absolute where it is << 1 (dark values), so near-zero references cannot dominate it; the
  cosine weights what a rendering sees. 0 is exact; 0.01 is about a 1 % error on the bright
  values.

On a grid every value is scored (no sampling error); on a random subset of points the MRE
comes with a standard error, clustered over points because a point's channels are
correlated: :func:`subset_mre` (the placement study's linearised ratio estimator, JAX) and
:func:`point_mre_np` (the fit's held-out points: spread of the per-point MREs, NumPy).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["Score", "mre_terms", "mre_percent", "subset_mre", "mre_terms_np", "mre_np", "mre_percent_np",
           "point_mre_np", "grid_score", "log_rmse_terms", "log_rmse_terms_np", "log_rmse"]


class Score(NamedTuple):
    """A reconstruction's error against a reference.

    Attributes:
        mre: mean relative error, percent, over the values with ref > 0.
        se: its standard error, percent (NaN where every grid value is scored).
        n: values scored (ref > 0).
        left_out: values left out because ref <= 0 (or NaN).
        log_rmse: the log-RMSE (NaN where not computed).
    """

    mre: float
    se: float = math.nan
    n: int = 0
    left_out: int = 0
    log_rmse: float = math.nan


def _relative(ref, rec):
    # |ref - rec| / ref where ref > 0, else 0 (the division never sees ref <= 0)
    ok = ref > 0
    return jnp.where(ok, jnp.abs(ref - rec) / jnp.where(ok, ref, 1.0), 0.0), ok


def mre_terms(ref: Float[Array, "..."], rec: Float[Array, "..."], axis=None):
    """Partial sums of the mean relative error: (sum of |ref - rec| / ref over points with
    ref > 0, number of such points, number of points left out because ref <= 0), over
    ``axis`` (None: all).

    Summed in float32 per block; callers accumulate blocks in float64 on the host or with
    pairwise sums so that 163 M terms lose no precision worth speaking of.
    """
    rel, ok = _relative(ref, rec)
    return rel.sum(axis), ok.sum(axis), (~ok).sum(axis)


def mre_percent(ref, rec) -> Float[Array, ""]:
    """Mean relative error in percent over the points whose reference is > 0 (paper Sec. 6.3:
    channels treated separately, all points averaged)."""
    s, n, _ = mre_terms(ref, rec)
    return 100.0 * s / jnp.maximum(n, 1)


def subset_mre(ref: Float[Array, "P C"], rec: Float[Array, "P C"]):
    """(MRE %, its standard error %) over P subset points: a ratio estimator
    sum(s_p) / sum(c_p) of per-point sums s_p of relative errors over the c_p channels with
    ref > 0; the standard error clusters the channels of a point (they are correlated) and
    linearises the ratio."""
    rel, ok = _relative(ref, rec)
    s = rel.sum(-1)
    c = ok.sum(-1).astype(rel.dtype)
    P = s.shape[0]
    R = s.sum() / jnp.maximum(c.sum(), 1.0)
    cbar = jnp.maximum(c.mean(), 1e-30)
    d = (s - R * c) / cbar
    se = jnp.sqrt(jnp.sum(d * d) / (P * (P - 1.0)))
    return 100.0 * R, 100.0 * se


def mre_terms_np(ref: np.ndarray, rec: np.ndarray, buf: np.ndarray | None = None) -> tuple[float, int, int]:
    """NumPy twin of :func:`mre_terms` for one block (same definition; the tests check they
    agree), in place so one block costs four passes over memory.

    Returns:
        (sum of |ref - rec| / ref over ref > 0, count of ref > 0, count of ref <= 0).
    """
    buf = np.empty(rec.shape, np.result_type(ref, rec)) if buf is None else buf
    np.subtract(rec, ref, out=buf)
    np.abs(buf, out=buf)
    ok = ref > 0
    n_ok = int(np.count_nonzero(ok))
    if n_ok == ok.size:
        np.divide(buf, ref, out=buf)
        # float32 pairwise sum within a block (4 M terms: relative error ~1e-7), float64 across.
        tot = float(buf.sum())
    else:
        np.divide(buf, ref, out=buf, where=ok)
        tot = float(buf.sum(where=ok))
    return tot, n_ok, ok.size - n_ok


def mre_np(blocks: Iterable[tuple[np.ndarray, np.ndarray]]) -> Score:
    """MRE over (ref, rec) blocks of one shape and dtype: :func:`mre_terms_np` per block,
    the blocks added in float64 (a grid streamed slab by slab is never held whole)."""
    tot, cnt, left = 0.0, 0, 0
    buf = None
    for r, s in blocks:
        buf = np.empty(s.shape, s.dtype) if buf is None else buf
        a, b, c = mre_terms_np(r, s, buf)
        tot += a
        cnt += b
        left += c
    return Score(100.0 * tot / max(cnt, 1), math.nan, cnt, left)


def mre_percent_np(ref: np.ndarray, rec: np.ndarray) -> float:
    """Mean relative error in percent over all channels of the points with ref > 0, in
    float64 (NaN when there is none)."""
    ref = np.asarray(ref, np.float64)
    rec = np.asarray(rec, np.float64)
    ok = ref > 0
    if not ok.any():
        return float("nan")
    return float(100.0 * np.mean(np.abs(rec[ok] - ref[ok]) / ref[ok]))


def point_mre_np(ref: np.ndarray, rec: np.ndarray) -> Score:
    """MRE of values (P, C) at P points with its standard error, percent, in float64: the
    error of the mean of the per-point MREs (a point's channels are correlated, so the
    points, not the values, are the independent draws). n and left_out count values."""
    ref = np.asarray(ref, np.float64)
    rec = np.asarray(rec, np.float64)
    pos = ref > 0
    rel = np.abs(rec[pos] - ref[pos]) / ref[pos]
    per_point = np.where(pos, np.abs(rec - ref) / np.where(pos, ref, 1.0), 0.0).sum(1) / np.maximum(pos.sum(1), 1)
    per_point = per_point[pos.any(1)]
    se = 100.0 * per_point.std(ddof=1) / np.sqrt(len(per_point)) if len(per_point) > 1 else float("nan")
    return Score(100.0 * float(rel.mean()), float(se), int(pos.sum()), int((~pos).sum()))


def grid_score(ref: np.ndarray, rec: np.ndarray, theta_i_deg, mre_only: bool = False) -> Score:
    """MRE (theta_v slab by slab, :func:`mre_np`) and, unless ``mre_only``, log-RMSE of a
    dense reconstruction on a grid [theta_i, theta_v, phi_i, phi_v, C]."""
    s = mre_np((ref[:, gv], rec[:, gv]) for gv in range(rec.shape[1]))
    return s if mre_only else s._replace(log_rmse=log_rmse(ref, rec, theta_i_deg))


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
