"""Reconstruction at arbitrary direction pairs: the formula of :mod:`slicejax.reconstruct`
evaluated term by term, all 32 slice values and 16 corners of every point.

:func:`point_geometry` precomputes, on the host, which slices, cells and weights each query
point uses; :func:`reconstruct_at` is pure and jit/vmap-able over states. This is the
specification the grid kernels (:mod:`.gather`, :mod:`.cells`) are tested against, and the
evaluator of the placement study's subset mode (MRE on a seeded random subset of grid
points). It shares only the slice lattice (:mod:`.lattice`) with them.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from slicejax._jit import device_array
from slicejax.defaults import DEFAULT_INTERP
from slicejax.interp1d import eval_rows, prepare_rows
from slicejax.reconstruct.lattice import brackets, collapse, lattice_cells, point_lut
from slicejax.slices import SliceStructure
from slicejax.transform import ValueTransform

__all__ = ["PointGeometry", "point_geometry", "reconstruct_at", "reconstruct_at_jit", "reconstruct_points"]


class PointGeometry(eqx.Module):
    """Static arrays for Q query points (build with :func:`point_geometry`).

    Subspace order s = 2 * da + db for the brackets (a + da, b + db); corner order
    00, 01, 10, 11 (x̄ȳ).
    """

    az_u: Int[Array, "Raz Maz"]
    az_t: Float[Array, " Maz"]
    h_u: Int[Array, "Rh Mh"]
    h_t: Float[Array, " Mh"]
    w_sub: Float[Array, "4 Q"]  # elevation weights of the 4 subspaces
    w_z: Float[Array, "2 Q"]  # theta_i bracket weights (1 - z, z)
    w_w: Float[Array, "2 Q"]  # theta_v bracket weights (1 - w, w)
    rows_ax: Int[Array, "4 2 Q"]
    t_ax: Float[Array, "2 Q"]
    rows_dg: Int[Array, "4 2 Q"]
    t_dg: Float[Array, "2 Q"]
    corner_u: Int[Array, "4 4 Q"]
    rows_h: Int[Array, "2 4 Q"]
    rows_v: Int[Array, "2 4 Q"]
    theta_i: Float[Array, " Q"]
    theta_v: Float[Array, " Q"]
    x: Float[Array, " Q"]
    y: Float[Array, " Q"]
    hv: bool = eqx.field(static=True)


def point_geometry(structure: SliceStructure, dirs_deg) -> PointGeometry:
    """Host-side precomputation for query direction pairs (Q, 4) in degrees."""
    p = structure.placement
    elev = structure.elev
    E, a_n = len(elev), p.a_n
    d = np.asarray(dirs_deg, np.float64).reshape(-1, 4)
    a, z = brackets(d[:, 0], elev)
    b, w = brackets(d[:, 2], elev)
    phi_i, phi_v = collapse(d[:, 0], d[:, 1], d[:, 2], d[:, 3])
    k, t_ax, m, t_dg, y, x, corners = lattice_cells(phi_i, phi_v, p.a_s, point_lut(structure), p.phi_0)
    subs = [(da, db) for da in (0, 1) for db in (0, 1)]
    w_sub = np.stack([(z if da else 1 - z) * (w if db else 1 - w) for da, db in subs])
    rows_ax = np.stack([[((a + da) * E + b + db) * 2 * a_n + k[j] for j in (0, 1)] for da, db in subs])
    rows_dg = np.stack([[(((a + da) * E + b + db) * 2 + 1) * a_n + m[j] for j in (0, 1)] for da, db in subs])
    corner_u = np.stack([[structure.corner_u[a + da, b + db, corners[j]] for j in range(4)] for da, db in subs])
    C = structure.points.shape[0]
    rows_h = np.stack([[(a + da) * C + corners[j] for j in range(4)] for da in (0, 1)])
    rows_v = np.stack([[(b + db) * C + structure.swap[corners[j]] for j in range(4)] for db in (0, 1)])
    M_az = structure.az_u.shape[-1]
    M_h = structure.h_u.shape[-1]
    hv = bool(p.hv and M_h)
    return PointGeometry(
        az_u=device_array(structure.az_u.reshape(-1, M_az), jnp.int32),
        az_t=device_array(structure.az_t),
        h_u=device_array(structure.h_u.reshape(-1, M_h) if hv else np.zeros((1, 1)), jnp.int32),
        h_t=device_array(structure.h_t if hv else np.zeros(1)),
        w_sub=device_array(w_sub),
        w_z=device_array(np.stack([1 - z, z])),
        w_w=device_array(np.stack([1 - w, w])),
        rows_ax=device_array(rows_ax, jnp.int32),
        t_ax=device_array(t_ax),
        rows_dg=device_array(rows_dg, jnp.int32),
        t_dg=device_array(t_dg),
        corner_u=device_array(corner_u, jnp.int32),
        rows_h=device_array(rows_h, jnp.int32),
        rows_v=device_array(rows_v, jnp.int32),
        theta_i=device_array(d[:, 0]),
        theta_v=device_array(d[:, 2]),
        x=device_array(x),
        y=device_array(y),
        hv=hv,
    )


def _masked_min(vals, weights):
    """Min over the leading axis of the values whose weight is non-zero (decision 4: only
    slice values that enter the interpolation bound it)."""
    return jnp.min(jnp.where(weights[..., None] > 0, vals, jnp.inf), axis=0)


def reconstruct_at(
    pg: PointGeometry, measured: Bool[Array, " U"], values: Float[Array, "U 3"], interp: str = DEFAULT_INTERP,
    transform: ValueTransform | None = None,
) -> Float[Array, "Q 3"]:
    """Reconstructed values (Q, 3) at the geometry's query points; with a ``transform``,
    interpolated in its domain and mapped back."""
    if transform is None:
        return _reconstruct_at(pg, measured, values, interp)
    return transform.inverse(_reconstruct_at(pg, measured, transform.forward(values), interp))


def _reconstruct_at(pg: PointGeometry, measured, values, interp: str):
    az = prepare_rows(pg.az_u, pg.az_t, True, measured, values, interp)
    x, y = pg.x[:, None], pg.y[:, None]
    wx = jnp.stack([1 - pg.x, pg.x])  # (2, Q)
    wy = jnp.stack([1 - pg.y, pg.y])
    w_corner = jnp.stack([wx[0] * wy[0], wx[0] * wy[1], wx[1] * wy[0], wx[1] * wy[1]])  # (4, Q)

    pv = eval_rows(az, pg.rows_ax, jnp.broadcast_to(pg.t_ax, pg.rows_ax.shape))  # (4, 2, Q, 3)
    qv = eval_rows(az, pg.rows_dg, jnp.broadcast_to(pg.t_dg, pg.rows_dg.shape))
    cv = values[pg.corner_u]  # (4, 4, Q, 3)
    ws = pg.w_sub[..., None]  # (4, Q, 1)
    p_s = (1 - y) * pv[:, 0] + y * pv[:, 1]  # (4, Q, 3)
    q_s = (1 - x) * qv[:, 0] + x * qv[:, 1]
    c_s = jnp.einsum("cq,scqk->sqk", w_corner, cv)
    # only subspaces with non-zero weight and slices with non-zero weight bound the result
    w_p = pg.w_sub[:, None, :] * wy[None]  # (4, 2, Q)
    w_q = pg.w_sub[:, None, :] * wx[None]
    if not pg.hv:
        pm = jnp.min(jnp.where(wy[None, :, :, None] > 0, pv, jnp.inf), axis=1)  # (4, Q, 3)
        qm = jnp.min(jnp.where(wx[None, :, :, None] > 0, qv, jnp.inf), axis=1)
        mn_s = jnp.minimum(pm, qm)
        r2d = jnp.maximum(p_s + q_s - c_s, mn_s)
        return jnp.sum(ws * r2d, axis=0)
    hp = prepare_rows(pg.h_u, pg.h_t, False, measured, values, interp)
    hv_ = eval_rows(hp, pg.rows_h, jnp.broadcast_to(pg.theta_v, pg.rows_h.shape))  # (2, 4, Q, 3)
    vv = eval_rows(hp, pg.rows_v, jnp.broadcast_to(pg.theta_i, pg.rows_v.shape))
    h = jnp.einsum("dq,cq,dcqk->qk", pg.w_z, w_corner, hv_)
    v = jnp.einsum("dq,cq,dcqk->qk", pg.w_w, w_corner, vv)
    p = jnp.sum(ws * p_s, axis=0)
    q = jnp.sum(ws * q_s, axis=0)
    c = jnp.sum(ws * c_s, axis=0)
    w_h = pg.w_z[:, None, :] * w_corner[None]  # (2, 4, Q)
    w_v = pg.w_w[:, None, :] * w_corner[None]
    Q = pg.x.shape[0]
    mn = jnp.min(
        jnp.stack([
            _masked_min(pv.reshape(8, Q, 3), w_p.reshape(8, Q)),
            _masked_min(qv.reshape(8, Q, 3), w_q.reshape(8, Q)),
            _masked_min(hv_.reshape(8, Q, 3), w_h.reshape(8, Q)),
            _masked_min(vv.reshape(8, Q, 3), w_v.reshape(8, Q)),
        ]),
        axis=0,
    )
    return jnp.maximum(p + q + h + v - 3.0 * c, mn)


reconstruct_at_jit = jax.jit(reconstruct_at, static_argnames=("interp",))


def reconstruct_points(
    structure: SliceStructure, measured, values, dirs_deg, interp: str = DEFAULT_INTERP,
    transform: ValueTransform | None = None,
) -> np.ndarray:
    """Reconstruction at arbitrary direction pairs (N, 4) in degrees, on the host: (N, 3)."""
    pg = point_geometry(structure, dirs_deg)
    return np.asarray(reconstruct_at_jit(pg, jnp.asarray(measured), jnp.asarray(values), interp, transform))
