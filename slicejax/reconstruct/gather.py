"""The gather kernel: the 4D formula on any evaluation grid, one theta_i slab at a time, each
grid point reading its slice values from the tables by index (:func:`reconstruct_slab`).

The elevation weights are folded into the slice tables before the per-point gathers. It
serves the grids where the cell layout of :mod:`.cells` does not apply (a_s / phi_step not an
even integer) and references prepared without it.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Float, Int

from slicejax._jit import device_array
from slicejax.metrics import mre_terms
from slicejax.reconstruct.tables import PhiPlane, SliceGeometry, SliceTables
from slicejax.transform import ValueTransform

__all__ = ["GatherGeometry", "gather_geometry", "GatherReference", "reconstruct_slab", "reconstruct",
           "relative_errors"]


class GatherGeometry(eqx.Module):
    """The :class:`.tables.PhiPlane` on the device, and the variant of the phi plane each
    slab (theta_i, theta_v) of the grid uses (build with :func:`gather_geometry`)."""

    ax_idx: Int[Array, "2 V P"]
    dg_idx: Int[Array, "2 V P"]
    y: Float[Array, "V P"]
    x: Float[Array, "V P"]
    corners: Int[Array, "4 V P"]
    variant: Int[Array, "G G"]


def gather_geometry(plane: PhiPlane, theta: np.ndarray) -> GatherGeometry:
    variant = (theta[:, None] == 0) * 1 + (theta[None, :] == 0) * 2
    return GatherGeometry(
        ax_idx=device_array(plane.ax_idx, jnp.int32),
        dg_idx=device_array(plane.dg_idx, jnp.int32),
        y=device_array(plane.y),
        x=device_array(plane.x),
        corners=device_array(plane.corners, jnp.int32),
        variant=device_array(variant, jnp.int32),
    )


class GatherReference(eqx.Module):
    """A reference prepared for :func:`relative_errors`: the reference itself [G, G, P, 3];
    ``n_ok``/``n_out`` (G, G) count the points used / left out (ref <= 0 or NaN) of every
    slab."""

    ref: Float[Array, "G G P 3"]
    n_ok: Int[Array, "G G"]
    n_out: Int[Array, "G G"]


def _gather(tab, idx):
    """tab (S, K, 3) at per-row indices idx (S, Q) -> (S, Q, 3)."""
    return jnp.take_along_axis(tab, idx[..., None], axis=1)


def _bilinear(c00, c01, c10, c11, x, y):
    """Eq. (1): corners c[x̄ȳ] (S, Q, 3), weights (S, Q)."""
    x = x[..., None]
    y = y[..., None]
    return (1 - x) * ((1 - y) * c00 + y * c01) + x * ((1 - y) * c10 + y * c11)


def reconstruct_slab(
    sg: SliceGeometry, gg: GatherGeometry, tabs: SliceTables, gi: Int[Array, ""]
) -> Float[Array, "G P 3"]:
    """Reconstruction of one theta_i slab of the grid: (n_theta_v, n_phi**2, 3), phi index
    flattened as phi_i * n_phi + phi_v."""
    dt = tabs.az.dtype
    a, z = sg.th_a[gi], sg.th_z[gi].astype(dt)
    b, w = sg.th_a, sg.th_z.astype(dt)[:, None, None]  # over all theta_v of the grid
    var = gg.variant[gi]  # (G,) phi-plane variant of each theta_v
    ax0, ax1 = gg.ax_idx[0][var], gg.ax_idx[1][var]  # (G, P)
    dg0, dg1 = gg.dg_idx[0][var], gg.dg_idx[1][var]
    y, x = gg.y[var].astype(dt), gg.x[var].astype(dt)
    cidx = [gg.corners[j][var] for j in range(4)]
    A0, A1 = tabs.az[a], tabs.az[a + 1]  # (E, AT, 3)
    sub = [  # (weight (G,1,1), axial/diagonal table (G, AT, 3), corners (G, C, 3))
        ((1 - z) * (1 - w), A0[b], tabs.corner[a][b]),
        ((1 - z) * w, A0[b + 1], tabs.corner[a][b + 1]),
        (z * (1 - w), A1[b], tabs.corner[a + 1][b]),
        (z * w, A1[b + 1], tabs.corner[a + 1][b + 1]),
    ]
    yy, xx = y[..., None], x[..., None]
    inf = jnp.asarray(jnp.inf, dt)
    # decision 4: only slice values entering with non-zero weight bound the result
    y_pos, x_pos = yy > 0, xx > 0
    if not sg.hv:
        out = 0.0
        for wt, tab, cv in sub:
            p0, p1 = _gather(tab, ax0), _gather(tab, ax1)
            q0, q1 = _gather(tab, dg0), _gather(tab, dg1)
            c = _bilinear(*[_gather(cv, ci) for ci in cidx], x, y)
            p = (1 - yy) * p0 + yy * p1
            q = (1 - xx) * q0 + xx * q1
            mn = jnp.minimum(jnp.minimum(p0, jnp.where(y_pos, p1, inf)),
                             jnp.minimum(q0, jnp.where(x_pos, q1, inf)))
            out = out + wt * jnp.maximum(p + q - c, mn)
        return out

    tab = sum(wt * t for wt, t, _ in sub)
    tmin = jnp.full_like(sub[0][1], jnp.inf)
    for wt, t, _ in sub:
        tmin = jnp.minimum(tmin, jnp.where(wt > 0, t, inf))
    cv = sum(wt * c for wt, _, c in sub)  # (G, C, 3)
    # horizontal slices at theta_i = E[a], E[a+1] through each corner, at the grid's theta_v
    h0 = jnp.swapaxes(tabs.h[a], 0, 1)  # (G, C, 3)
    h1 = jnp.swapaxes(tabs.h[a + 1], 0, 1)
    # vertical slices at theta_v = E[b], E[b+1]: reciprocal images of horizontal slices
    v0 = tabs.h[b][:, sg.swap, gi]  # (G, C, 3)
    v1 = tabs.h[b + 1][:, sg.swap, gi]
    kc = (1 - z) * h0 + z * h1 + (1 - w) * v0 + w * v1 - 3.0 * cv
    kmin = jnp.minimum(
        jnp.minimum(jnp.where(z < 1, h0, inf), jnp.where(z > 0, h1, inf)),
        jnp.minimum(jnp.where(w < 1, v0, inf), jnp.where(w > 0, v1, inf)),
    )
    r = (
        (1 - yy) * _gather(tab, ax0)
        + yy * _gather(tab, ax1)
        + (1 - xx) * _gather(tab, dg0)
        + xx * _gather(tab, dg1)
        + _bilinear(*[_gather(kc, ci) for ci in cidx], x, y)
    )
    mn = jnp.minimum(
        jnp.minimum(_gather(tmin, ax0), jnp.where(y_pos, _gather(tmin, ax1), inf)),
        jnp.minimum(_gather(tmin, dg0), jnp.where(x_pos, _gather(tmin, dg1), inf)),
    )
    corner_pos = [None, y_pos, x_pos, x_pos & y_pos]  # weights of c00, c01, c10, c11
    for ci, pos in zip(cidx, corner_pos):
        k = _gather(kmin, ci)
        mn = jnp.minimum(mn, k if pos is None else jnp.where(pos, k, inf))
    return jnp.maximum(r, mn)


def reconstruct(sg: SliceGeometry, gg: GatherGeometry, tabs: SliceTables, tf: ValueTransform):
    """The dense grid [G, G, N, N, 3], every value mapped back by ``tf``."""
    G, N = sg.theta.shape[0], sg.n_phi
    out = lax.map(lambda gi: tf.inverse(reconstruct_slab(sg, gg, tabs, gi)), jnp.arange(G))
    return out.reshape(G, G, N, N, 3)


def relative_errors(sg: SliceGeometry, gg: GatherGeometry, tabs: SliceTables, ref: GatherReference,
                    tf: ValueTransform) -> Float[Array, "G G"]:
    """Per slab, the sum of |ref - rec| / ref over the points with ref > 0."""
    G = sg.theta.shape[0]

    def slab(gi):
        r = ref.ref[gi]  # (G, P, 3)
        rec = tf.inverse(reconstruct_slab(sg, gg, tabs, gi)).astype(r.dtype)
        return mre_terms(r, rec, axis=(1, 2))[0]

    return lax.map(slab, jnp.arange(G))
