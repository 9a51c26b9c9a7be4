"""Interpolation along slices: fixed-capacity rows with a measured mask.

A *row* is one slice's dyadic grid of positions ``t`` (degrees, ascending) of which some are
measured. Values between measured positions are interpolated linearly or by PCHIP (the
shape-preserving cubic of Fritsch & Carlson, with SciPy's ``PchipInterpolator`` end
conditions on non-periodic rows). Periodic rows (axial/diagonal slices, period 360 deg)
wrap. Pure JAX; rows are batched along axis 0.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from slicejax.defaults import DEFAULT_INTERP, INTERPOLATIONS

__all__ = ["RowPrep", "prepare_rows", "eval_rows", "grid_interval", "INTERPOLATIONS"]

PERIOD = 360.0


class RowPrep(NamedTuple):
    """Per-row data for evaluation. Shapes: (R, M) and (R, M, 3)."""

    t: Float[Array, " M"]
    v: Float[Array, "R M 3"]
    last_incl: Int[Array, "R M"]  # last measured index <= j, -1 if none
    first_incl: Int[Array, "R M"]  # first measured index >= j, M if none
    d: Float[Array, "R M 3"] | None  # PCHIP slopes at measured positions (None: linear)
    periodic: bool


def _take(x, i):
    if x.ndim == 3:
        return jnp.take_along_axis(x, i[..., None], axis=1)
    return jnp.take_along_axis(x, i, axis=1)


def _pchip_interior(h0, h1, m0, m1):
    """SciPy's PCHIP slope at an interior point from its left/right intervals."""
    w1 = 2.0 * h1 + h0
    w2 = h1 + 2.0 * h0
    same = (jnp.sign(m0) == jnp.sign(m1)) & (m0 != 0) & (m1 != 0)
    safe0 = jnp.where(same, m0, 1.0)
    safe1 = jnp.where(same, m1, 1.0)
    return jnp.where(same, (w1 + w2) / (w1 / safe0 + w2 / safe1), 0.0)


def _pchip_edge(h0, h1, m0, m1):
    """SciPy's one-sided three-point PCHIP end slope (``_edge_case``)."""
    d = ((2.0 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
    d = jnp.where(jnp.sign(d) != jnp.sign(m0), 0.0, d)
    clip = (jnp.sign(m0) != jnp.sign(m1)) & (jnp.abs(d) > 3.0 * jnp.abs(m0))
    return jnp.where(clip, 3.0 * m0, d)


def _nearest_measured(m: Bool[Array, "R M"]) -> tuple[Int[Array, "R M"], Int[Array, "R M"]]:
    """Per row, the last measured index <= j (-1 if none) and the first >= j (M if none).

    One scan over the columns doing both running extrema: XLA's CPU backend lowers each
    ``lax.cummax``/``cummin`` to a tree of three reduce-windows, which is slower to compile
    and to run than this one loop.
    """
    R, M = m.shape
    idx = jnp.arange(M, dtype=jnp.int32)

    def step(carry, x):
        last, first = carry
        mf, ml, j = x
        last = jnp.where(mf, j, last)
        first = jnp.where(ml, M - 1 - j, first)
        return (last, first), (last, first)

    init = (jnp.full((R,), -1, jnp.int32), jnp.full((R,), M, jnp.int32))
    _, (last, first) = lax.scan(step, init, (m.T, m[:, ::-1].T, idx))
    return last.T, first[::-1].T


def prepare_rows(
    u_rows: Int[Array, "R M"],
    t: Float[Array, " M"],
    periodic: bool,
    measured: Bool[Array, " U"],
    values: Float[Array, "U 3"],
    interp: str = DEFAULT_INTERP,
) -> RowPrep:
    """Gather each row's samples and precompute what evaluation needs."""
    if interp not in INTERPOLATIONS:
        raise ValueError(f"interp = {interp!r}; expected one of {INTERPOLATIONS}")
    R, M = u_rows.shape
    m = measured[u_rows]
    v = values[u_rows]
    last_incl, first_incl = _nearest_measured(m)
    d = None
    if interp == "pchip":
        prev = jnp.concatenate([jnp.full((R, 1), -1), last_incl[:, :-1]], axis=1)
        nxt = jnp.concatenate([first_incl[:, 1:], jnp.full((R, 1), M)], axis=1)
        tj = jnp.broadcast_to(t, (R, M))
        if periodic:
            last = last_incl[:, -1:]
            first = first_incl[:, :1]
            pi = jnp.where(prev >= 0, prev, last)
            ni = jnp.where(nxt < M, nxt, first)
            tp = jnp.where(prev >= 0, t[jnp.clip(prev, 0)], t[pi] - PERIOD)
            tn = jnp.where(nxt < M, t[jnp.clip(nxt, 0, M - 1)], t[ni] + PERIOD)
            h0 = (tj - tp)[..., None]
            h1 = (tn - tj)[..., None]
            m0 = (v - _take(v, pi)) / h0
            m1 = (_take(v, ni) - v) / h1
            d = _pchip_interior(h0, h1, m0, m1)
        else:
            has_p = prev >= 0
            has_n = nxt < M
            pi = jnp.clip(prev, 0, M - 1)
            ni = jnp.clip(nxt, 0, M - 1)
            safe = lambda x: jnp.where(x > 0, x, 1.0)  # noqa: E731
            h0 = safe(tj - t[pi])[..., None]
            h1 = safe(t[ni] - tj)[..., None]
            m0 = (v - _take(v, pi)) / h0
            m1 = (_take(v, ni) - v) / h1
            d_int = _pchip_interior(h0, h1, m0, m1)
            # left end: intervals (j, n1), (n1, n2)
            n1 = ni
            n2 = _take(nxt, n1)
            has_n2 = has_n & (n2 < M)
            n2c = jnp.clip(n2, 0, M - 1)
            hb = safe(t[n2c] - t[n1])[..., None]
            mb = (_take(v, n2c) - _take(v, n1)) / hb
            d_left = jnp.where(has_n2[..., None], _pchip_edge(h1, hb, m1, mb), m1)
            # right end: intervals (p1, j), (p2, p1)
            p1 = pi
            p2 = _take(prev, p1)
            has_p2 = has_p & (p2 >= 0)
            p2c = jnp.clip(p2, 0, M - 1)
            ha = safe(t[p1] - t[p2c])[..., None]
            ma = (_take(v, p1) - _take(v, p2c)) / ha
            d_right = jnp.where(has_p2[..., None], _pchip_edge(h0, ha, m0, ma), m0)
            d = jnp.where(
                (has_p & has_n)[..., None],
                d_int,
                jnp.where(has_n[..., None], d_left, jnp.where(has_p[..., None], d_right, 0.0)),
            )
        d = jnp.where(m[..., None], d, 0.0)
    return RowPrep(t, v, last_incl, first_incl, d, periodic)


def grid_interval(t, tq, periodic: bool):
    """Index j of the grid interval [t[j], t[j+1]) holding each tq (host, NumPy): what
    :func:`eval_rows` computes when not given it, for positions known in advance."""
    dt = jax.dtypes.canonicalize_dtype(np.float64)  # the precision eval_rows works in
    t = np.asarray(t, dt)
    tq = np.asarray(tq, dt)
    tq = np.mod(tq, dt.type(PERIOD)) if periodic else tq
    return np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 1).astype(np.int32)


def eval_rows(prep: RowPrep, rows: Int[Array, "..."], tq: Float[Array, "..."],
              j: Int[Array, "..."] | None = None) -> Float[Array, "... 3"]:
    """Interpolated values of rows ``rows`` at parameters ``tq`` (degrees, same shape);
    ``j``: their grid intervals (:func:`grid_interval`), when known in advance."""
    t = prep.t
    M = t.shape[0]
    shape = jnp.broadcast_shapes(jnp.shape(rows), jnp.shape(tq))
    rows = jnp.broadcast_to(rows, shape).ravel()
    tq = jnp.broadcast_to(tq, shape).ravel()
    if prep.periodic:
        tq = jnp.mod(tq, PERIOD)
    if j is None:
        j = jnp.clip(jnp.searchsorted(t, tq, side="right") - 1, 0, M - 1)
    else:
        j = jnp.broadcast_to(j, shape).ravel()
    a = prep.last_incl[rows, j]
    b = jnp.where(j + 1 < M, prep.first_incl[rows, jnp.clip(j + 1, 0, M - 1)], M)
    if prep.periodic:
        a_w = a < 0
        b_w = b >= M
        a = jnp.where(a_w, prep.last_incl[rows, M - 1], a)
        b = jnp.where(b_w, prep.first_incl[rows, 0], b)
        ta = t[a] - jnp.where(a_w, PERIOD, 0.0)
        tb = t[b] + jnp.where(b_w, PERIOD, 0.0)
    else:
        a0 = a
        a = jnp.where(a < 0, b, a)
        b = jnp.where(b >= M, a0, b)
        ta, tb = t[a], t[b]
    va = prep.v[rows, a]
    vb = prep.v[rows, b]
    h = tb - ta
    s = jnp.where(h > 0, (tq - ta) / jnp.where(h > 0, h, 1.0), 0.0)[:, None]
    if prep.d is None:
        out = va + (vb - va) * s
    else:
        da = prep.d[rows, a]
        db = prep.d[rows, b]
        hh = h[:, None]
        s2 = s * s
        s3 = s2 * s
        out = (
            (2 * s3 - 3 * s2 + 1) * va
            + (s3 - 2 * s2 + s) * hh * da
            + (-2 * s3 + 3 * s2) * vb
            + (s3 - s2) * hh * db
        )
    return out.reshape(shape + (3,))
