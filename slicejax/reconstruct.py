"""Reconstruction of the 4D BRDF from samples on the slices (paper Sec. 5; decision 4).

Inside a cell of the slice lattice of a subspace, with ``x`` the position between the two
diagonal slices and ``y`` between the two axial slices (both in [0, 1]), the paper's Eq. (2)
is ``r = max(p + q - c, min(p_x0, p_x1, q_0y, q_1y))``. In 4D (derivation in
docs/reconstruction.md) every term is also interpolated linearly over the two elevation
brackets ``z`` (theta_i) and ``w`` (theta_v), and the horizontal (``h``, along theta_v) and
vertical (``v``, along theta_i) slices through the cell's corners join in:

    r = max(p + q + h + v - 3 c, min(all 32 slice values used))

* ``c``: multilinear interpolation of the 16 corner samples (4 cell corners x 4 subspaces);
* ``p``/``q``: the 8 axial/diagonal slice values (2 slices x 4 subspaces) at the point's
  position along them, trilinear over (y | x, z, w);
* ``h``/``v``: the 8 horizontal/vertical slice values (4 corners x 2 elevations) at the
  point's theta_v / theta_i, trilinear over (x, y, z | w).

``hv=False`` gives the paper's comparison variant, the earlier method of its Ref. [2]: the 2D
Eq. (2) in each of the four bracketing subspaces, then bilinear over elevations.

Two implementations share the slice interpolation (:mod:`slicejax.interp1d`):
:func:`reconstruct_points` evaluates the formula at arbitrary direction pairs (a direct,
readable reference); :func:`reconstruct_slab`/:func:`reconstruct_grid`/:func:`grid_mre`
evaluate it on the regular evaluation grid, where the elevation weights are folded into the
slice tables before the per-point gathers.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from slicejax.grid import Grid
from slicejax.interp1d import eval_rows, prepare_rows
from slicejax.slices import SliceStructure

__all__ = [
    "ReconGeometry",
    "recon_geometry",
    "slice_tables",
    "reconstruct_points",
    "reconstruct_slab",
    "reconstruct_grid",
    "grid_mre",
    "mre_from_terms",
    "PreparedReference",
    "prepare_reference",
]


# --------------------------------------------------------------------------- host geometry


def _brackets(theta: np.ndarray, elev: np.ndarray):
    """Elevation bracket index a and weight z of each theta (degrees)."""
    theta = np.clip(np.asarray(theta, np.float64), elev[0], elev[-1])
    a = np.clip(np.searchsorted(elev, theta, side="right") - 1, 0, len(elev) - 2)
    z = (theta - elev[a]) / (elev[a + 1] - elev[a])
    return a.astype(np.int32), z


def _cells(phi_i, phi_v, a_s: float, lut: np.ndarray):
    """Cell of the slice lattice of each (phi_i, phi_v) (degrees, any shape).

    Returns the axial slice numbers (k0, k1) and target phi_v on them (t0, t1), the
    diagonal ones (m0, m1, s0, s1), the weights y (between axial) and x (between diagonal)
    and the corner point indices c[x̄ȳ] in order (00, 01, 10, 11).
    """
    a_n = int(round(360.0 / a_s))
    phi_i = np.mod(np.asarray(phi_i, np.float64), 360.0)
    phi_v = np.mod(np.asarray(phi_v, np.float64), 360.0)
    u = phi_v - phi_i  # constant along an axial slice (alpha = u)
    w = phi_i + phi_v  # constant along a diagonal slice (beta = w)
    iu = np.floor(u / a_s + 1e-9)
    iw = np.floor(w / a_s + 1e-9)
    y = u / a_s - iu
    x = w / a_s - iw
    al = np.stack([iu, iu + 1]) * a_s  # (2, ...) alpha0, alpha1 (unwrapped)
    be = np.stack([iw, iw + 1]) * a_s
    k = np.mod(np.stack([iu, iu + 1]), a_n).astype(np.int32)
    m = np.mod(np.stack([iw, iw + 1]), a_n).astype(np.int32)
    t_ax = np.mod((al + w) / 2.0, 360.0)  # phi_v where axial alpha meets the point's beta-line
    t_dg = np.mod((u + be) / 2.0, 360.0)
    half = a_s / 2.0
    corners = []
    for bx in (0, 1):
        for ay in (0, 1):
            cv = (al[ay] + be[bx]) / 2.0
            ci = (be[bx] - al[ay]) / 2.0
            qi = np.mod(np.round(ci / half), 2 * a_n).astype(np.int64)
            qv = np.mod(np.round(cv / half), 2 * a_n).astype(np.int64)
            corners.append(lut[qi, qv])
    return k, t_ax, m, t_dg, y, x, np.stack(corners)


def _collapse(theta_i, phi_i, theta_v, phi_v):
    """At theta = 0 the azimuth is meaningless (decision 1); the reconstruction then puts the
    query on a slice: phi_i := phi_v where theta_i = 0, phi_v := phi_i where theta_v = 0, and
    both 0 where both are. The rule is symmetric, so reconstruction stays reciprocal."""
    ti0 = np.abs(theta_i) < 1e-9
    tv0 = np.abs(theta_v) < 1e-9
    pi = np.where(ti0, np.where(tv0, 0.0, phi_v), phi_i)
    pv = np.where(tv0, np.where(ti0, 0.0, phi_i), phi_v)
    return pi, pv


def _point_lut(structure: SliceStructure) -> np.ndarray:
    a_n = structure.placement.a_n
    half = structure.placement.a_s / 2.0
    lut = np.full((2 * a_n, 2 * a_n), -1, np.int32)
    q = np.round(structure.points / half).astype(np.int64)
    lut[q[:, 0], q[:, 1]] = np.arange(len(q))
    return lut


class ReconGeometry(eqx.Module):
    """Static arrays of one placement on one grid (device arrays; build with
    :func:`recon_geometry`).

    The ``cl_*`` fields describe the *cell layout* of the phi plane that the fast grid path
    uses (None where it does not apply, see :func:`recon_geometry`): every cell of the slice
    lattice holds the same pattern of grid points, ``(p, jy, jx)`` with local position
    ``ly = 2 jy + p`` between the axial slices and ``lx = 2 jx + p`` between the diagonal
    ones, so axial values depend on ``(p, jx, cell)`` only, diagonal values on
    ``(p, jy, cell)`` only and corner values on the cell only.
    """

    elev: Float[Array, " E"]
    az_u: Int[Array, "Raz Maz"]  # all axial/diagonal rows, (a, b, type, k) flattened
    az_t: Float[Array, " Maz"]
    az_targets: Float[Array, "Raz T"]  # phi_v of the T table entries of each row
    h_u: Int[Array, "Rh Mh"]  # all horizontal rows, (a, c) flattened
    h_t: Float[Array, " Mh"]
    corner_u: Int[Array, "E E C"]
    swap: Int[Array, " C"]
    theta: Float[Array, " G"]
    th_a: Int[Array, " G"]
    th_z: Float[Array, " G"]
    # per phi-grid point (flattened phi_i * n_phi + phi_v): flat table indices and weights
    # four variants (theta_i = 0: +1, theta_v = 0: +2) of the phi plane, see _collapse
    ax_idx: Int[Array, "2 V P"]
    dg_idx: Int[Array, "2 V P"]
    y: Float[Array, "V P"]
    x: Float[Array, "V P"]
    corners: Int[Array, "4 V P"]
    variant: Int[Array, "G G"]
    # cell layout (variant 0): table index of the axial (A0, A1) and diagonal (D0, D1) values
    cl_idx: Int[Array, "4 2 J Cn"] | None
    cl_corner: Int[Array, "4 Cn"] | None  # corner point of each cell, order 00, 01, 10, 11
    cl_y: Float[Array, "2 J"] | None  # y of (p, jy)
    cl_x: Float[Array, "2 J"] | None  # x of (p, jx)
    cl_pos: Int[Array, " P"] | None  # flat cell-layout index (p, jy, jx, cell) of each phi point
    cl_nat: Int[Array, " P"] | None  # phi point of each flat cell-layout index (inverse)
    e_n: int = eqx.field(static=True)
    a_n: int = eqx.field(static=True)
    n_targets: int = eqx.field(static=True)
    hv: bool = eqx.field(static=True)
    a_s: float = eqx.field(static=True)
    n_phi: int = eqx.field(static=True, default=0)
    # runs (b, g0, g1) of the theta_v indices g0 <= g < g1 (all > 0) sharing bracket b; empty
    # when the cell layout does not apply
    groups: tuple = eqx.field(static=True, default=())

    @property
    def fast(self) -> bool:
        """Whether the cell-layout path applies (see :func:`recon_geometry`)."""
        return bool(self.groups)


def _cell_layout(L: float, P: int, ax_idx, dg_idx, y, x, corners):
    """Cell layout of the phi plane from the per-point arrays of variant 0, or None when the
    cells do not all hold the same point pattern (``a_s / phi_step`` not an even integer).

    Every consistency the fast path relies on is checked here against the per-point arrays
    (which follow the reference formula), so a layout that is returned is exact."""
    Li = int(round(L))
    if abs(L - Li) > 1e-9 or Li < 2 or Li % 2:
        return None
    J = Li // 2
    ly = np.rint(y * Li).astype(np.int64)
    lx = np.rint(x * Li).astype(np.int64)
    if (
        np.abs(y * Li - ly).max() > 1e-6 or np.abs(x * Li - lx).max() > 1e-6
        or ly.min() < 0 or lx.min() < 0 or ly.max() >= Li or lx.max() >= Li
        or np.any(ly % 2 != lx % 2)
    ):
        return None
    p, jy, jx = ly % 2, ly // 2, lx // 2
    cells, cell = np.unique(corners[0], return_inverse=True)
    Cn = len(cells)
    if Cn * 2 * J * J != P:
        return None
    pos = ((p * J + jy) * J + jx) * Cn + cell
    if len(np.unique(pos)) != P:
        return None

    def table(vals, keys, shape):
        t = np.zeros(shape, vals.dtype)
        t[(slice(None),) * (vals.ndim - 1) + keys] = vals
        ok = np.array_equal(t[(slice(None),) * (vals.ndim - 1) + keys], vals)
        return t if ok else None

    ax = table(ax_idx, (p, jx, cell), (2, 2, J, Cn))
    dg = table(dg_idx, (p, jy, cell), (2, 2, J, Cn))
    cy = table(y[None], (p, jy), (1, 2, J))
    cx = table(x[None], (p, jx), (1, 2, J))
    cc = table(corners, (cell,), (4, Cn))
    if any(t is None for t in (ax, dg, cy, cx, cc)):
        return None
    nat = np.empty(P, np.int64)
    nat[pos] = np.arange(P)
    return dict(cl_idx=np.concatenate([ax, dg]), cl_corner=cc, cl_y=cy[0], cl_x=cx[0],
                cl_pos=pos, cl_nat=nat)


def recon_geometry(structure: SliceStructure, grid: Grid) -> ReconGeometry:
    """Precompute the static index arrays of a placement on a grid (host, NumPy).

    The fast cell-layout path of :func:`grid_mre`/:func:`reconstruct_grid` applies when
    ``a_s / phi_step`` is an even integer (true for every placement of the paper's Table 1 on
    the 2-degree evaluation grid); other combinations use the gather path.
    """
    p = structure.placement
    if abs(grid.theta_max - p.theta_max) > 1e-9:
        raise ValueError(
            f"grid theta_max = {grid.theta_max:g} differs from placement theta_max = {p.theta_max:g}"
        )
    a_n, e_n = p.a_n, len(structure.elev)
    M_az = structure.az_u.shape[-1]
    # table entries along axial/diagonal rows: phi_v = alpha/2 + i * phi_step/2 (mod 360)
    dt = grid.phi_step / 2.0
    T = int(round(360.0 / dt))
    rows = np.arange(e_n * e_n * 2 * a_n)
    offset = (rows % a_n) * p.a_s / 2.0
    targets = np.mod(offset[:, None] + np.arange(T)[None, :] * dt, 360.0)

    lut = _point_lut(structure)
    pi, pv = np.meshgrid(grid.phi, grid.phi, indexing="ij")
    # four variants of the phi plane: (theta_i = 0?, theta_v = 0?) -> index 1 * ti0 + 2 * tv0
    one = np.ones(pi.size)
    var = [_collapse(one * ti, pi.ravel(), one * tv, pv.ravel()) for tv in (1, 0) for ti in (1, 0)]
    pi = np.stack([v[0] for v in var])
    pv = np.stack([v[1] for v in var])
    k, t_ax, m, t_dg, y, x, corners = _cells(pi, pv, p.a_s, lut)
    off_k = k * p.a_s / 2.0
    off_m = m * p.a_s / 2.0
    i_ax = np.round(np.mod(t_ax - off_k, 360.0) / dt).astype(np.int64) % T
    i_dg = np.round(np.mod(t_dg - off_m, 360.0) / dt).astype(np.int64) % T
    ax_idx = (0 * a_n + k) * T + i_ax  # index into a (2 * a_n * T) table of one subspace
    dg_idx = (1 * a_n + m) * T + i_dg
    th_a, th_z = _brackets(grid.theta, structure.elev)
    M_h = structure.h_u.shape[-1]
    h_u = structure.h_u.reshape(-1, M_h) if M_h else np.zeros((1, 1), np.int32)
    h_t = structure.h_t if M_h else np.zeros(1)
    theta = grid.theta
    variant = (theta[:, None] == 0) * 1 + (theta[None, :] == 0) * 2
    P = pi.shape[1]
    cl = _cell_layout(p.a_s / grid.phi_step, P, ax_idx[:, 0], dg_idx[:, 0], y[0], x[0],
                      corners[:, 0])
    groups = ()
    # the fast path handles the theta = 0 slabs (collapsed phi plane) apart: they must be
    # exactly the first row and column
    if cl is not None and theta[0] == 0 and np.all(theta[1:] > 0) and len(theta) > 1:
        g = np.arange(1, len(theta))
        cuts = np.flatnonzero(np.diff(th_a[g])) + 1
        groups = tuple(
            (int(th_a[r[0]]), int(r[0]), int(r[-1]) + 1) for r in np.split(g, cuts)
        )
    else:
        cl = None
    cl = cl or dict.fromkeys(("cl_idx", "cl_corner", "cl_y", "cl_x", "cl_pos", "cl_nat"))
    as_int = lambda v: None if v is None else jnp.asarray(v, jnp.int32)  # noqa: E731
    as_float = lambda v: None if v is None else jnp.asarray(v)  # noqa: E731
    return ReconGeometry(
        elev=jnp.asarray(structure.elev),
        az_u=jnp.asarray(structure.az_u.reshape(-1, M_az), jnp.int32),
        az_t=jnp.asarray(structure.az_t),
        az_targets=jnp.asarray(targets),
        h_u=jnp.asarray(h_u, jnp.int32),
        h_t=jnp.asarray(h_t),
        corner_u=jnp.asarray(structure.corner_u, jnp.int32),
        swap=jnp.asarray(structure.swap, jnp.int32),
        theta=jnp.asarray(theta),
        th_a=jnp.asarray(th_a),
        th_z=jnp.asarray(th_z),
        ax_idx=jnp.asarray(ax_idx, jnp.int32),
        dg_idx=jnp.asarray(dg_idx, jnp.int32),
        y=jnp.asarray(y),
        x=jnp.asarray(x),
        corners=jnp.asarray(corners, jnp.int32),
        variant=jnp.asarray(variant, jnp.int32),
        cl_idx=as_int(cl["cl_idx"]),
        cl_corner=as_int(cl["cl_corner"]),
        cl_y=as_float(cl["cl_y"]),
        cl_x=as_float(cl["cl_x"]),
        cl_pos=as_int(cl["cl_pos"]),
        cl_nat=as_int(cl["cl_nat"]),
        e_n=e_n,
        a_n=a_n,
        n_targets=T,
        hv=bool(p.hv and M_h),
        a_s=float(p.a_s),
        n_phi=len(grid.phi),
        groups=groups,
    )


# --------------------------------------------------------------------------- slice tables


class SliceTables(NamedTuple):
    """Slice values on the grid's needs: ``az`` (E, E, 2 a_n T, 3) axial/diagonal rows at
    their table entries; ``h`` (E, C, G, 3) horizontal rows at the grid's thetas;
    ``corner`` (E, E, C, 3) intersection samples."""

    az: Float[Array, "E E AT 3"]
    h: Float[Array, "E C G 3"]
    corner: Float[Array, "E E C 3"]


def slice_tables(
    rg: ReconGeometry, measured: Bool[Array, " U"], values: Float[Array, "U 3"], interp: str
) -> SliceTables:
    """Interpolate every slice at the positions the grid needs."""
    E, a_n, T = rg.e_n, rg.a_n, rg.n_targets
    prep = prepare_rows(rg.az_u, rg.az_t, True, measured, values, interp)
    R = rg.az_u.shape[0]
    az = eval_rows(prep, jnp.arange(R)[:, None], rg.az_targets).reshape(E, E, 2 * a_n * T, 3)
    C = rg.swap.shape[0]
    if rg.hv:
        hp = prepare_rows(rg.h_u, rg.h_t, False, measured, values, interp)
        h = eval_rows(hp, jnp.arange(rg.h_u.shape[0])[:, None], rg.theta[None, :])
        h = h.reshape(E, C, -1, 3)
    else:
        h = jnp.zeros((E, C, rg.theta.shape[0], 3), values.dtype)
    return SliceTables(az, h, values[rg.corner_u])


# --------------------------------------------------------------------------- gather path


def _gather(tab, idx):
    """tab (S, K, 3) at per-row indices idx (S, Q) -> (S, Q, 3)."""
    return jnp.take_along_axis(tab, idx[..., None], axis=1)


def _bilinear(c00, c01, c10, c11, x, y):
    """Eq. (1): corners c[x̄ȳ] (S, Q, 3), weights (S, Q)."""
    x = x[..., None]
    y = y[..., None]
    return (1 - x) * ((1 - y) * c00 + y * c01) + x * ((1 - y) * c10 + y * c11)


def _eval_gather(rg: ReconGeometry, tabs: SliceTables, gi, gv, pts) -> Float[Array, "S Q 3"]:
    """Reconstruction at the grid points (gi[s], gv[s], pts[s, q]) by per-point gathers.

    Args:
        rg: the geometry.
        tabs: the slice tables.
        gi, gv: (S,) theta_i / theta_v grid indices of S slabs.
        pts: (S, Q) phi-plane point indices (phi_i * n_phi + phi_v) in each slab.
    """
    dt = tabs.az.dtype
    a, z = rg.th_a[gi], rg.th_z[gi].astype(dt)[:, None, None]
    b, w = rg.th_a[gv], rg.th_z[gv].astype(dt)[:, None, None]
    var = rg.variant[gi, gv][:, None]  # (S, 1) phi-plane variant of each slab
    ax0, ax1 = rg.ax_idx[0][var, pts], rg.ax_idx[1][var, pts]  # (S, Q)
    dg0, dg1 = rg.dg_idx[0][var, pts], rg.dg_idx[1][var, pts]
    y, x = rg.y[var, pts].astype(dt), rg.x[var, pts].astype(dt)
    cidx = [rg.corners[j][var, pts] for j in range(4)]
    sub = [  # (weight (S,1,1), axial/diagonal table (S, AT, 3), corners (S, C, 3))
        ((1 - z) * (1 - w), tabs.az[a, b], tabs.corner[a, b]),
        ((1 - z) * w, tabs.az[a, b + 1], tabs.corner[a, b + 1]),
        (z * (1 - w), tabs.az[a + 1, b], tabs.corner[a + 1, b]),
        (z * w, tabs.az[a + 1, b + 1], tabs.corner[a + 1, b + 1]),
    ]
    yy, xx = y[..., None], x[..., None]
    if not rg.hv:
        out = 0.0
        for wt, tab, cv in sub:
            p0, p1 = _gather(tab, ax0), _gather(tab, ax1)
            q0, q1 = _gather(tab, dg0), _gather(tab, dg1)
            c = _bilinear(*[_gather(cv, ci) for ci in cidx], x, y)
            p = (1 - yy) * p0 + yy * p1
            q = (1 - xx) * q0 + xx * q1
            mn = jnp.minimum(jnp.minimum(p0, p1), jnp.minimum(q0, q1))
            out = out + wt * jnp.maximum(p + q - c, mn)
        return out

    tab = sum(wt * t for wt, t, _ in sub)
    tmin = jnp.minimum(jnp.minimum(sub[0][1], sub[1][1]), jnp.minimum(sub[2][1], sub[3][1]))
    cv = sum(wt * c for wt, _, c in sub)  # (S, C, 3)
    z, w = z[:, :, 0, None], w[:, :, 0, None]
    # horizontal slices at theta_i = E[a], E[a+1] through each corner, at the slab's theta_v
    h0, h1 = tabs.h[a, :, gv], tabs.h[a + 1, :, gv]  # (S, C, 3)
    # vertical slices at theta_v = E[b], E[b+1]: reciprocal images of horizontal slices
    sw = rg.swap[None, :]
    v0, v1 = tabs.h[b[:, None], sw, gi[:, None]], tabs.h[b[:, None] + 1, sw, gi[:, None]]
    kc = (1 - z) * h0 + z * h1 + (1 - w) * v0 + w * v1 - 3.0 * cv
    kmin = jnp.minimum(jnp.minimum(h0, h1), jnp.minimum(v0, v1))
    r = (
        (1 - yy) * _gather(tab, ax0)
        + yy * _gather(tab, ax1)
        + (1 - xx) * _gather(tab, dg0)
        + xx * _gather(tab, dg1)
        + _bilinear(*[_gather(kc, ci) for ci in cidx], x, y)
    )
    mn = jnp.minimum(
        jnp.minimum(_gather(tmin, ax0), _gather(tmin, ax1)),
        jnp.minimum(_gather(tmin, dg0), _gather(tmin, dg1)),
    )
    for ci in cidx:
        mn = jnp.minimum(mn, _gather(kmin, ci))
    return jnp.maximum(r, mn)


def reconstruct_slab(rg: ReconGeometry, tabs: SliceTables, gi: Int[Array, ""]) -> Float[Array, "G P 3"]:
    """Reconstruction of one theta_i slab of the grid by per-point gathers (the general
    path): (n_theta_v, n_phi**2, 3), phi index flattened as phi_i * n_phi + phi_v."""
    G, P = rg.theta.shape[0], rg.y.shape[1]
    gv = jnp.arange(G)
    pts = jnp.broadcast_to(jnp.arange(P), (G, P))
    return _eval_gather(rg, tabs, jnp.full(G, gi), gv, pts)


# --------------------------------------------------------------------------- cell path
#
# In the cell layout the phi plane of a slab is an array [p, jy, jx, cell, channel]. At a
# point, with F, H, MA functions of (p, jx, cell) and G, J, MD of (p, jy, cell),
#
#     r = max(F + G + y H + x J, min(MA, MD))
#
# hv=True: F = A0 + k00, H = A1 - A0 + (k01 - k00) + x kxy, G = D0, J = D1 - D0 + (k10 - k00),
# with A0/A1 (D0/D1) the elevation-weighted axial (diagonal) values, k.. the corner values
# of kc = h + v - 3 c and kxy = k11 - k10 - k01 + k00 (expanding the bilinear corner term);
# MA/MD are the minima over all subspaces of the axial/diagonal values, MA also over the
# h/v values of the four corners. hv=False (Ref. [2]) sums four such terms, one per
# subspace, each with its elevation weight folded in (wt max(r, m) = max(wt r, wt m)).
#
# So a grid point costs a handful of broadcast operations and no gather: XLA's CPU gathers
# are scalar loads with index arithmetic, an order of magnitude slower than the vectorised
# loops that broadcasts give. The channel and cell axes are innermost, contiguous in every
# operand (600 floats for a_s = 36), which is what the vector loops run over.


class _CellPrep(NamedTuple):
    """Per-call cell-layout tables shared by all slabs."""

    azc: Float[Array, "E E 4 2 J Cn 3"]  # A0, A1, D0, D1 of every subspace
    mab: Float[Array, "E1 E1 2 2 J Cn 3"] | None  # hv: minima of (A0, A1), (D0, D1) per bracket pair
    kl: Float[Array, "G G 4 Cn 3"] | None  # hv: k00, k01 - k00, k10 - k00, kxy per slab
    km: Float[Array, "G G Cn 3"] | None  # hv: min of the h/v values of the 4 corners per slab
    cc: Float[Array, "E E 4 Cn 3"] | None  # hv=False: corner samples of every subspace


def _cell_prep(rg: ReconGeometry, tabs: SliceTables) -> _CellPrep:
    azc = tabs.az[:, :, rg.cl_idx]  # (E, E, 4, 2, J, Cn, 3)
    if not rg.hv:
        return _CellPrep(azc, None, None, None, tabs.corner[:, :, rg.cl_corner])
    dt = azc.dtype
    m = jnp.stack([jnp.minimum(azc[:, :, 0], azc[:, :, 1]), jnp.minimum(azc[:, :, 2], azc[:, :, 3])], 2)
    m = jnp.minimum(m[:-1], m[1:])
    mab = jnp.minimum(m[:, :-1], m[:, 1:])  # (E-1, E-1, 2, 2, J, Cn, 3)
    # corner terms of every slab (gi, gv), first on the C intersection points
    a, z = rg.th_a, rg.th_z.astype(dt)
    h = tabs.h  # (E, C, G, 3)
    h0 = jnp.transpose(h[a], (0, 2, 1, 3))  # (Gi, Gv, C, 3): h at theta_i = E[a], theta_v
    h1 = jnp.transpose(h[a + 1], (0, 2, 1, 3))
    hs = h[:, rg.swap]  # vertical slices: reciprocal images
    v0 = jnp.transpose(hs[a], (2, 0, 1, 3))  # (Gi, Gv, C, 3): at theta_v = E[b], theta_i
    v1 = jnp.transpose(hs[a + 1], (2, 0, 1, 3))
    zi, wv = z[:, None, None, None], z[None, :, None, None]
    cor = tabs.corner
    c0 = (1 - wv) * cor[a][:, a] + wv * cor[a][:, a + 1]  # (Gi, Gv, C, 3) at theta_i = E[a]
    c1 = (1 - wv) * cor[a + 1][:, a] + wv * cor[a + 1][:, a + 1]
    cv = (1 - zi) * c0 + zi * c1
    kc = (1 - zi) * h0 + zi * h1 + (1 - wv) * v0 + wv * v1 - 3.0 * cv
    kmin = jnp.minimum(jnp.minimum(h0, h1), jnp.minimum(v0, v1))
    k = kc[:, :, rg.cl_corner]  # (Gi, Gv, 4, Cn, 3)
    kl = jnp.stack([k[:, :, 0], k[:, :, 1] - k[:, :, 0], k[:, :, 2] - k[:, :, 0],
                    k[:, :, 3] - k[:, :, 2] - k[:, :, 1] + k[:, :, 0]], 2)
    km = kmin[:, :, rg.cl_corner]
    km = jnp.minimum(jnp.minimum(km[:, :, 0], km[:, :, 1]), jnp.minimum(km[:, :, 2], km[:, :, 3]))
    return _CellPrep(azc, mab, kl, km, None)


def _gi_tables(rg: ReconGeometry, cp: _CellPrep, gi):
    """Per-point factors of the slabs (gi, g) for all g > 0, in cell layout.

    Returns (F, H, MA, G, J, MD): the first three (nt, n, 2, J, Cn, 3) over (p, jx), the
    others over (p, jy); nt = 1 (hv) or 4 (one per subspace, hv=False).
    """
    dt = cp.azc.dtype
    a = rg.th_a[gi]
    z = rg.th_z[gi].astype(dt)
    take = lambda arr, i: lax.dynamic_index_in_dim(arr, i, 0, keepdims=False)  # noqa: E731
    A0s, A1s = take(cp.azc, a), take(cp.azc, a + 1)  # (E, 4, 2, J, Cn, 3) at E[a], E[a+1]
    x = rg.cl_x.astype(dt)[None, :, :, None, None]  # (1, 2, J, 1, 1)
    # elevation weights per theta_v run: b is static in a run, so slices replace gathers
    runs = [(b, rg.th_z[g0:g1].astype(dt).reshape(-1, 1, 1, 1, 1, 1)) for b, g0, g1 in rg.groups]
    cat = lambda parts: jnp.concatenate(parts, 0) if len(parts) > 1 else parts[0]  # noqa: E731
    if rg.hv:
        Z = (1 - z) * A0s + z * A1s  # (E, 4, ...)
        T = cat([(1 - w) * Z[b] + w * Z[b + 1] for b, w in runs])  # (n, 4, 2, J, Cn, 3)
        M = take(cp.mab, a)  # (E-1, 2, 2, J, Cn, 3)
        M = cat([jnp.broadcast_to(M[b], w.shape[:1] + M.shape[1:]) for b, w in runs])
        kl = take(cp.kl, gi)[1:, :, None, None]  # (n, 4, 1, 1, Cn, 3)
        km = take(cp.km, gi)[1:, None, None]  # (n, 1, 1, Cn, 3)
        A0, A1, D0, D1 = T[:, 0], T[:, 1], T[:, 2], T[:, 3]
        F = A0 + kl[:, 0]
        H = (A1 - A0) + kl[:, 1] + x * kl[:, 3]
        Jt = (D1 - D0) + kl[:, 2]
        MA = jnp.minimum(M[:, 0], km)
        return F[None], H[None], MA[None], D0[None], Jt[None], M[:, 1][None]
    out = [[] for _ in range(6)]
    for da in (0, 1):
        As = A1s if da else A0s
        Cs = take(cp.cc, a + da)  # (E, 4, Cn, 3)
        zw = z if da else 1 - z
        for db in (0, 1):
            parts = [[] for _ in range(6)]
            for b, w in runs:
                wt = zw * (w if db else 1 - w)  # (n, 1, 1, 1, 1, 1)
                A0, A1, D0, D1 = (As[b + db, i][None] for i in range(4))  # (1, 2, J, Cn, 3)
                c = Cs[b + db][None, :, None, None]  # (1, 4, 1, 1, Cn, 3)
                c00, c01, c10, c11 = c[:, 0], c[:, 1], c[:, 2], c[:, 3]
                wt = wt[:, 0]
                vals = (
                    wt * (A0 - c00),
                    wt * ((A1 - A0) - (c01 - c00) - x * (c11 - c10 - c01 + c00)),
                    wt * jnp.minimum(A0, A1),
                    wt * D0,
                    wt * ((D1 - D0) - (c10 - c00)),
                    wt * jnp.minimum(D0, D1),
                )
                for lst, v in zip(parts, vals):
                    lst.append(v)
            for lst, pl in zip(out, parts):
                lst.append(cat(pl))
    return tuple(jnp.stack(o) for o in out)


def _cell_values(tb, y, x, k):
    """Reconstruction at the points with jx = k of a block of slabs: (n, 2, J(jy), Cn, 3)."""
    F, H, MA, G, Jt, MD = tb
    yy = y[None, :, :, None, None]
    xx = x[:, k][None, :, None, None, None]
    out = None
    for t in range(F.shape[0]):
        r = F[t][:, :, k, None] + G[t] + yy * H[t][:, :, k, None] + xx * Jt[t]
        v = jnp.maximum(r, jnp.minimum(MA[t][:, :, k, None], MD[t]))
        out = v if out is None else out + v
    return out


def _cell_block(rg, cp, gi):
    """Dense reconstruction of the slabs (gi, g > 0), cell layout (n, 2, J, J, Cn, 3)."""
    tb = _gi_tables(rg, cp, gi)
    dt = cp.azc.dtype
    y, x = rg.cl_y.astype(dt), rg.cl_x.astype(dt)
    J = y.shape[1]
    return jnp.stack([_cell_values(tb, y, x, k) for k in range(J)], 3)


def _cell_block_err(rg, cp, gi, inv):
    """Sum over the slabs (gi, g > 0) of |rec * inv - 1| (n,), inv in cell layout."""
    tb = _gi_tables(rg, cp, gi)
    dt = cp.azc.dtype
    y, x = rg.cl_y.astype(dt), rg.cl_x.astype(dt)
    J = y.shape[1]
    acc = None
    # The jx axis is summed here, term by term, so that the whole per-point computation is
    # one XLA loop fusion (vectorised over the contiguous cell and channel axes, split across
    # cores) writing a J-times smaller array. A fused reduction would run XLA's scalar
    # reduction loop instead, several times slower.
    for k in range(J):
        e = jnp.abs(_cell_values(tb, y, x, k) * inv[:, :, :, k].astype(dt) - 1)
        acc = e if acc is None else acc + e
    # An identity (a select) that YNNPACK cannot take keeps the fusion above with XLA; YNNPACK
    # then does only the final reduction, which it runs at memory speed.
    acc = jnp.where(jnp.isnan(acc), jnp.nan, acc)
    return acc.sum(axis=(1, 2, 3, 4))


def _special_values(rg: ReconGeometry, tabs: SliceTables):
    """Values of the slabs with theta_i = 0 or theta_v = 0, where the phi plane collapses
    (see :func:`_collapse`) to one line: theta_i = 0 gives r(phi_i, phi_v) = R(phi_v), theta_v
    = 0 gives R(phi_i). Returns (row (G, N, 3): slabs (0, g) over phi_v; col (G-1, N, 3):
    slabs (g, 0), g > 0, over phi_i)."""
    G, N = rg.theta.shape[0], rg.n_phi
    ph = jnp.arange(N)
    g = jnp.arange(G)
    row = _eval_gather(rg, tabs, jnp.zeros(G, jnp.int32), g, jnp.broadcast_to(ph, (G, N)))
    col = _eval_gather(rg, tabs, g[1:], jnp.zeros(G - 1, jnp.int32),
                       jnp.broadcast_to(ph * N, (G - 1, N)))
    return row, col


# --------------------------------------------------------------------------- grid evaluation


class PreparedReference(eqx.Module):
    """A reference on the grid prepared for :func:`grid_mre` (:func:`prepare_reference`).

    In the cell layout, ``inv`` holds 1 / ref (0 where ref <= 0 or NaN: left out) of the
    slabs with theta_i, theta_v > 0 as [g_i - 1, g_v - 1, p, jy, jx, cell, channel];
    ``inv_row``/``inv_col`` the slabs (0, g) and (g > 0, 0) in the natural layout
    [g, phi_i, phi_v, channel]. Otherwise ``inv`` is the reference itself [G, G, P, 3].
    ``n_ok``/``n_out`` (G, G) count the points used / left out of every slab.
    """

    inv: Array
    inv_row: Array | None
    inv_col: Array | None
    n_ok: Int[Array, "G G"]
    n_out: Int[Array, "G G"]
    cell: bool = eqx.field(static=True)


def prepare_reference(rg: ReconGeometry, ref) -> PreparedReference:
    """Reorder a reference [theta_i, theta_v, phi_i, phi_v, channel] once for
    :func:`grid_mre` against this geometry (the layout depends on the placement's a_s and
    the grid). Costs about one pass of a gather over the reference."""
    return _prepare_reference_jit(rg, jnp.asarray(ref))


def _prepare_reference(rg: ReconGeometry, ref) -> PreparedReference:
    G, N = rg.theta.shape[0], rg.n_phi
    ref = ref.reshape(G, G, N, N, 3)
    ok = ref > 0
    n_ok = ok.sum(axis=(2, 3, 4), dtype=jnp.int32)
    n_out = N * N * 3 - n_ok
    if not rg.fast:
        return PreparedReference(ref.reshape(G, G, N * N, 3), None, None, n_ok, n_out, False)
    inv = jnp.where(ok, 1.0 / jnp.where(ok, ref, 1.0), 0.0).astype(ref.dtype)
    J, Cn = rg.cl_y.shape[1], rg.cl_corner.shape[1]
    reg = inv[1:, 1:].reshape(G - 1, G - 1, N * N, 3)[:, :, rg.cl_nat]
    reg = reg.reshape(G - 1, G - 1, 2, J, J, Cn, 3)
    return PreparedReference(reg, inv[0], inv[1:, 0], n_ok, n_out, True)


_prepare_reference_jit = jax.jit(_prepare_reference)


def reconstruct_grid(
    rg: ReconGeometry, measured, values, interp: str = "linear"
) -> Float[Array, "G G N N 3"]:
    """The dense BRDF on the grid, [theta_i, theta_v, phi_i, phi_v, channel]."""
    tabs = slice_tables(rg, measured, values, interp)
    G, N = rg.theta.shape[0], rg.n_phi
    if not rg.fast:
        out = lax.map(lambda gi: reconstruct_slab(rg, tabs, gi), jnp.arange(G))
        return out.reshape(G, G, N, N, 3)
    cp = _cell_prep(rg, tabs)
    row, col = _special_values(rg, tabs)
    Q = N * N

    def regular(gi):
        v = _cell_block(rg, cp, gi).reshape(G - 1, Q, 3)[:, rg.cl_pos]  # natural order
        c = jnp.broadcast_to(col[gi - 1][:, None], (N, N, 3)).reshape(1, Q, 3)
        return jnp.concatenate([c, v], 0)

    def first(gi):
        return jnp.broadcast_to(row[:, None], (G, N, N, 3)).reshape(G, Q, 3)

    out = lax.map(lambda gi: lax.cond(gi == 0, first, regular, gi), jnp.arange(G))
    return out.reshape(G, G, N, N, 3)


def grid_mre(rg: ReconGeometry, measured, values, ref, interp: str = "linear"):
    """MRE terms of the reconstruction against a reference on the grid, one theta_i slab at
    a time so the reconstruction is never held whole.

    Args:
        rg: the geometry.
        measured, values: the sampler state's mask and values.
        ref: the reference [theta_i, theta_v, phi_i, phi_v, 3], or better, the same prepared
            once by :func:`prepare_reference` (else it is prepared on every call).
        interp: "linear" or "pchip".

    Returns:
        Per-slab arrays (G, G): sum of relative errors, points used, points left out
        (reference <= 0). Sum them on the host in float64 (:func:`mre_from_terms`): one
        float32 accumulator over 163 M terms would lose digits.
    """
    if not isinstance(ref, PreparedReference):
        ref = _prepare_reference(rg, ref)
    tabs = slice_tables(rg, measured, values, interp)
    G = rg.theta.shape[0]
    if not ref.cell:
        def slab(gi):
            r = ref.inv[gi]  # (G, P, 3): here the reference itself
            rec = reconstruct_slab(rg, tabs, gi).astype(r.dtype)
            ok = r > 0
            return jnp.where(ok, jnp.abs(r - rec) / jnp.where(ok, r, 1.0), 0.0).sum(axis=(1, 2))

        return lax.map(slab, jnp.arange(G)), ref.n_ok, ref.n_out
    cp = _cell_prep(rg, tabs)
    row, col = _special_values(rg, tabs)
    dt = cp.azc.dtype
    # theta_i = 0 / theta_v = 0 slabs: the collapsed value is constant along phi_i / phi_v
    s_row = jnp.abs(row[:, None] * ref.inv_row.astype(dt) - 1).sum(axis=(1, 2, 3))
    s_col = jnp.abs(col[:, :, None] * ref.inv_col.astype(dt) - 1).sum(axis=(1, 2, 3))
    s_reg = lax.map(lambda a: _cell_block_err(rg, cp, a[0], a[1]), (jnp.arange(1, G), ref.inv))
    s = jnp.concatenate([s_col[:, None], s_reg], 1)
    s = jnp.concatenate([s_row[None], s], 0)
    # a left-out point has inv = 0 and so added exactly 1 above
    return s - ref.n_out.astype(s.dtype), ref.n_ok, ref.n_out


def mre_from_terms(terms) -> tuple[float, int]:
    """(MRE in percent, points left out) from :func:`grid_mre`'s per-slab terms."""
    s, n, e = (np.asarray(t, np.float64) for t in terms)
    return 100.0 * float(s.sum()) / max(float(n.sum()), 1.0), int(e.sum())


# --------------------------------------------------------------------------- point evaluation


def reconstruct_points(
    structure: SliceStructure, measured, values, dirs_deg, interp: str = "linear"
) -> np.ndarray:
    """Reconstruction at arbitrary direction pairs (N, 4) in degrees: the formula evaluated
    term by term (all 32 slice values and 16 corners of each point), without the grid
    shortcuts. Returns (N, 3)."""
    p = structure.placement
    elev = structure.elev
    E, a_n = len(elev), p.a_n
    d = np.asarray(dirs_deg, np.float64).reshape(-1, 4)
    a, z = _brackets(d[:, 0], elev)
    b, w = _brackets(d[:, 2], elev)
    phi_i, phi_v = _collapse(d[:, 0], d[:, 1], d[:, 2], d[:, 3])
    k, t_ax, m, t_dg, y, x, corners = _cells(phi_i, phi_v, p.a_s, _point_lut(structure))
    M_az = structure.az_u.shape[-1]
    az = prepare_rows(
        jnp.asarray(structure.az_u.reshape(-1, M_az)), jnp.asarray(structure.az_t), True,
        measured, values, interp,
    )
    hv = p.hv and structure.h_u.shape[-1] > 0
    if hv:
        M_h = structure.h_u.shape[-1]
        hp = prepare_rows(
            jnp.asarray(structure.h_u.reshape(-1, M_h)), jnp.asarray(structure.h_t), False,
            measured, values, interp,
        )
    vals = jnp.asarray(values)
    C = structure.points.shape[0]
    swap = structure.swap
    cu = structure.corner_u

    def bil(c4):  # c4 list in order 00, 01, 10, 11 -> (N, 3)
        xx, yy = x[:, None], y[:, None]
        return (1 - xx) * ((1 - yy) * c4[0] + yy * c4[1]) + xx * ((1 - yy) * c4[2] + yy * c4[3])

    c_tot = p_tot = q_tot = h_tot = v_tot = 0.0
    r2d = 0.0
    raw = []
    for da in (0, 1):
        for db in (0, 1):
            aa, bb = a + da, b + db
            wt = ((z if da else 1 - z) * (w if db else 1 - w))[:, None]
            rows_ax = [((aa * E + bb) * 2 + 0) * a_n + k[j] for j in (0, 1)]
            rows_dg = [((aa * E + bb) * 2 + 1) * a_n + m[j] for j in (0, 1)]
            pv = [eval_rows(az, jnp.asarray(rows_ax[j]), jnp.asarray(t_ax[j])) for j in (0, 1)]
            qv = [eval_rows(az, jnp.asarray(rows_dg[j]), jnp.asarray(t_dg[j])) for j in (0, 1)]
            cv = [vals[cu[aa, bb, corners[j]]] for j in range(4)]
            pp = (1 - y[:, None]) * pv[0] + y[:, None] * pv[1]
            qq = (1 - x[:, None]) * qv[0] + x[:, None] * qv[1]
            cc = bil(cv)
            raw += pv + qv
            c_tot = c_tot + wt * cc
            p_tot = p_tot + wt * pp
            q_tot = q_tot + wt * qq
            mn2 = jnp.minimum(jnp.minimum(pv[0], pv[1]), jnp.minimum(qv[0], qv[1]))
            r2d = r2d + wt * jnp.maximum(pp + qq - cc, mn2)
    if not hv:
        return np.asarray(r2d)
    for da in (0, 1):
        aa = a + da
        wt = (z if da else 1 - z)[:, None]
        hs = [eval_rows(hp, jnp.asarray(aa * C + corners[j]), jnp.asarray(d[:, 2])) for j in range(4)]
        raw += hs
        h_tot = h_tot + wt * bil(hs)
    for db in (0, 1):
        bb = b + db
        wt = (w if db else 1 - w)[:, None]
        vs = [
            eval_rows(hp, jnp.asarray(bb * C + swap[corners[j]]), jnp.asarray(d[:, 0]))
            for j in range(4)
        ]
        raw += vs
        v_tot = v_tot + wt * bil(vs)
    mn = raw[0]
    for r in raw[1:]:
        mn = jnp.minimum(mn, r)
    return np.asarray(jnp.maximum(p_tot + q_tot + h_tot + v_tot - 3.0 * c_tot, mn))


reconstruct_grid_jit = jax.jit(reconstruct_grid, static_argnames=("interp",))
grid_mre_jit = jax.jit(grid_mre, static_argnames=("interp",))
