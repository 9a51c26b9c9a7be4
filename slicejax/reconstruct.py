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

import hashlib
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from slicejax._jit import backend_jit, device_array
from slicejax.defaults import DEFAULT_INTERP
from slicejax.grid import Grid
from slicejax.interp1d import eval_rows, grid_interval, prepare_rows
from slicejax.slices import SliceStructure
from slicejax.transform import ValueTransform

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
    "prepare_reference_jit",
    "prepared_layout_key",
    "grid_mre_jit",
    "reconstruct_grid_jit",
]


# the untransformed method: ValueTransform's "none" returns its input as it is
_IDENTITY = ValueTransform(np.zeros(3, np.float32), "none")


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
    az_j: Int[Array, "Raz T"]  # their grid intervals along the row
    h_u: Int[Array, "Rh Mh"]  # all horizontal rows, (a, c) flattened
    h_t: Float[Array, " Mh"]
    h_j: Int[Array, " G"]  # grid interval of each theta of the grid along a horizontal row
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
    cl_diag: Int[Array, " N"] | None  # (jx, cell) index of the diagonal point (phi, phi)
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
        got = t[(slice(None),) * (vals.ndim - 1) + keys]
        # y, x differ between cells by rounding only (u / a_s - floor(u / a_s))
        ok = np.array_equal(got, vals) if vals.dtype.kind == "i" else np.allclose(got, vals, 0, 1e-12)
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
    N = int(round(np.sqrt(P)))
    diag = pos[np.arange(N) * (N + 1)]  # the points (phi, phi): u = 0, so p = jy = 0
    if N * N != P or diag.max() >= J * Cn:
        return None
    return dict(cl_idx=np.concatenate([ax, dg]), cl_corner=cc, cl_y=cy[0], cl_x=cx[0],
                cl_pos=pos, cl_nat=nat, cl_diag=diag)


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
    cl = cl or dict.fromkeys(("cl_idx", "cl_corner", "cl_y", "cl_x", "cl_pos", "cl_nat", "cl_diag"))
    as_int = lambda v: None if v is None else device_array(v, jnp.int32)  # noqa: E731
    as_float = lambda v: None if v is None else device_array(v)  # noqa: E731
    return ReconGeometry(
        elev=device_array(structure.elev),
        az_u=device_array(structure.az_u.reshape(-1, M_az), jnp.int32),
        az_t=device_array(structure.az_t),
        az_targets=device_array(targets),
        az_j=device_array(grid_interval(structure.az_t, targets, True)),
        h_u=device_array(h_u, jnp.int32),
        h_t=device_array(h_t),
        h_j=device_array(grid_interval(h_t, theta, False)),
        corner_u=device_array(structure.corner_u, jnp.int32),
        swap=device_array(structure.swap, jnp.int32),
        theta=device_array(theta),
        th_a=device_array(th_a),
        th_z=device_array(th_z),
        ax_idx=device_array(ax_idx, jnp.int32),
        dg_idx=device_array(dg_idx, jnp.int32),
        y=device_array(y),
        x=device_array(x),
        corners=device_array(corners, jnp.int32),
        variant=device_array(variant, jnp.int32),
        cl_idx=as_int(cl["cl_idx"]),
        cl_corner=as_int(cl["cl_corner"]),
        cl_y=as_float(cl["cl_y"]),
        cl_x=as_float(cl["cl_x"]),
        cl_pos=as_int(cl["cl_pos"]),
        cl_nat=as_int(cl["cl_nat"]),
        cl_diag=as_int(cl["cl_diag"]),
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
    az = eval_rows(prep, jnp.arange(R)[:, None], rg.az_targets, rg.az_j).reshape(E, E, 2 * a_n * T, 3)
    C = rg.swap.shape[0]
    if rg.hv:
        hp = prepare_rows(rg.h_u, rg.h_t, False, measured, values, interp)
        h = eval_rows(hp, jnp.arange(rg.h_u.shape[0])[:, None], rg.theta[None, :], rg.h_j[None, :])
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


def reconstruct_slab(rg: ReconGeometry, tabs: SliceTables, gi: Int[Array, ""]) -> Float[Array, "G P 3"]:
    """Reconstruction of one theta_i slab of the grid: (n_theta_v, n_phi**2, 3), phi index
    flattened as phi_i * n_phi + phi_v."""
    dt = tabs.az.dtype
    a, z = rg.th_a[gi], rg.th_z[gi].astype(dt)
    b, w = rg.th_a, rg.th_z.astype(dt)[:, None, None]  # over all theta_v of the grid
    var = rg.variant[gi]  # (G,) phi-plane variant of each theta_v
    ax0, ax1 = rg.ax_idx[0][var], rg.ax_idx[1][var]  # (G, P)
    dg0, dg1 = rg.dg_idx[0][var], rg.dg_idx[1][var]
    y, x = rg.y[var].astype(dt), rg.x[var].astype(dt)
    cidx = [rg.corners[j][var] for j in range(4)]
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
    if not rg.hv:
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
    v0 = tabs.h[b][:, rg.swap, gi]  # (G, C, 3)
    v1 = tabs.h[b + 1][:, rg.swap, gi]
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



# --------------------------------------------------------------------------- cell path
#
# In the cell layout the phi plane of a slab is an array [p, jy, jx, cell, channel]. At a
# point, with F, H, MA functions of (p, jx, cell) and G, J, MD of (p, jy, cell),
#
#     r = max(F + G + y H + x J, min(MA, MD))
#
# hv=True: F = A0 + k00, H = A1 - A0 + (k01 - k00) + x kxy, G = D0, J = D1 - D0 + (k10 - k00),
# with A0/A1 (D0/D1) the elevation-weighted axial (diagonal) values, k.. the corner values
# of kc = h + v - 3 c and kxy = k11 - k10 - k01 + k00 (the bilinear corner term expanded);
# MA/MD are the minima over all four subspaces of the axial/diagonal values, MA also over
# the h/v values of the four corners. hv=False (Ref. [2]) sums four such terms, one per
# subspace, each times its elevation weight (wt max(r, m) = max(wt r, wt m), wt >= 0).
#
# A grid point thus costs a dozen vector operations on broadcast operands and no gather:
# XLA's CPU gathers are scalar loads with index arithmetic, an order of magnitude slower.
# The cell and channel axes are innermost, contiguous in every operand (600 floats for
# a_s = 36): the vector loops run over them.
#
# Work is split into blocks of B consecutive theta_v slabs of one theta_i that share the
# elevation bracket b of theta_v (B = the longest such run): then every table a block reads
# is a dynamic slice, and the block's tables (~1 MB) stay in cache between the fusion that
# forms them and the one that consumes them. Runs shorter than B take the window
# [s, s + B) with s = min(g0, G - B); the slots outside the run are computed and dropped.


class _CellPrep(NamedTuple):
    """Per-call cell-layout tables shared by all blocks."""

    az: Float[Array, "E E T 2 J K"]  # hv: A0, A1-A0, D0, D1-D0; else the 8 per-subspace tables
    mab: Float[Array, "E E 4 2 J K"] | None  # hv: per subspace min(A0, A1), A0, min(D0, D1), D0
    hc: Float[Array, "E G 4 K"] | None  # hv: horizontal slices at theta_i = E[e] through the
    # corners j of each cell, at theta_v = theta[g]
    vc: Float[Array, "E G 4 K"] | None  # hv: vertical ones at theta_v = E[e], at theta_i = theta[g]
    cc: Float[Array, "E E 4 K"] | None  # hv: corner samples of every subspace


def _runs(rg: ReconGeometry):
    """Static block structure: B, per run (b, g0, g1, s) and the block of each (gi, gv)."""
    G = rg.theta.shape[0]
    B = max(g1 - g0 for _, g0, g1 in rg.groups)
    runs = [(b, g0, g1, min(g0, G - B)) for b, g0, g1 in rg.groups]
    return B, runs


def _merge(a):
    """Merge the (cell, channel) axes: every cell-path array ends in one contiguous axis of
    K = 3 Cn floats. XLA's CPU loops vectorise the innermost axis only; a channel axis of 3
    there runs them on 3 of 4 lanes with masked loads."""
    return a.reshape(a.shape[:-2] + (a.shape[-2] * a.shape[-1],))


def _cell_prep(rg: ReconGeometry, tabs: SliceTables) -> _CellPrep:
    E = rg.e_n
    # Gathers inside a loop: XLA would otherwise fuse the slice interpolation into them and
    # evaluate every table entry twice over with scalar code.
    per_sub = lambda tab, idx: lax.map(lambda t: t[idx], tab)  # noqa: E731
    azc = per_sub(tabs.az.reshape((E * E,) + tabs.az.shape[2:]), rg.cl_idx)
    azc = azc.reshape((E, E) + azc.shape[1:])  # (E, E, 4, 2, J, Cn, 3): A0, A1, D0, D1
    A0, A1, D0, D1 = (azc[:, :, i] for i in range(4))
    if not rg.hv:
        c = tabs.corner[:, :, rg.cl_corner][:, :, :, None, None]  # (E, E, 4, 1, 1, Cn, 3)
        c00, c01, c10, c11 = (c[:, :, i] for i in range(4))
        x = rg.cl_x.astype(azc.dtype)[:, :, None, None]  # (2, J, 1, 1)
        az = jnp.stack([
            A0 - c00,
            (A1 - A0) - (c01 - c00) - x * (c11 - c10 - c01 + c00),
            jnp.minimum(A0, A1),
            D0,
            (D1 - D0) - (c10 - c00),
            jnp.minimum(D0, D1),
            A0,  # the bound on the y = 0 row (A1 has weight 0 there)
            D0,  # ... on the x = 0 column
        ], 2)
        return _CellPrep(_merge(az), None, None, None, None)
    az = jnp.stack([A0, A1 - A0, D0, D1 - D0], 2)
    # per-subspace minima: all, and without the weight-0 slice on the y = 0 row / x = 0 column
    mn = jnp.stack([jnp.minimum(A0, A1), A0, jnp.minimum(D0, D1), D0], 2)  # (E, E, 4, 2, J, Cn, 3)
    h = jnp.swapaxes(tabs.h, 1, 2)  # (E, G, C, 3)
    hc = lax.map(lambda t: t[:, rg.cl_corner], h)  # (E, G, 4, Cn, 3)
    vc = lax.map(lambda t: t[:, rg.swap[rg.cl_corner]], h)  # reciprocal images: vertical slices
    return _CellPrep(*map(_merge, (az, mn, hc, vc, tabs.corner[:, :, rg.cl_corner])))


def _at(arr, *idx):
    """``arr[idx]`` for scalar (traced) indices in range, as one dynamic slice: the same
    value, and tracing it costs a tenth of NumPy-style indexing."""
    return _window(arr, idx, (1,) * len(idx)).reshape(arr.shape[len(idx):])


def _window(arr, start, size):
    """``arr[start : start + size]`` for a traced start in range, or with tuples, the same
    along the first axes; one dynamic slice without JAX's handling of negative starts."""
    start, size = (start, size) if isinstance(size, tuple) else ((start,), (size,))
    starts = [lax.convert_element_type(i, np.int32) for i in start] + [np.int32(0)] * (arr.ndim - len(start))
    return lax.dynamic_slice(arr, starts, size + arr.shape[len(size):], allow_negative_indices=False)


def _block_corners(rg: ReconGeometry, cp: _CellPrep, gi, b, s, B: int):
    """hv: the corner factors of a block: kc = h + v - 3 c at the four corners (00, 01, 10,
    11) of every cell (B, 4, K), and the minimum of the h/v values of weight > 0 at each."""
    dt = cp.az.dtype
    a = _at(rg.th_a, gi)
    z = _at(rg.th_z, gi).astype(dt)
    wc = _window(rg.th_z, s, B).astype(dt).reshape(B, 1, 1)
    h0 = _window(_at(cp.hc, a), s, B)  # (B, 4, K)
    h1 = _window(_at(cp.hc, a + 1), s, B)
    v0, v1 = _at(cp.vc, b, gi), _at(cp.vc, b + 1, gi)  # (4, K)
    c0 = (1 - z) * _at(cp.cc, a, b) + z * _at(cp.cc, a + 1, b)
    c1 = (1 - z) * _at(cp.cc, a, b + 1) + z * _at(cp.cc, a + 1, b + 1)
    kc = (1 - z) * h0 + z * h1 + (1 - wc) * v0 + wc * v1 - 3.0 * (c0 + wc * (c1 - c0))
    inf = jnp.asarray(jnp.inf, dt)
    km = jnp.minimum(
        jnp.minimum(jnp.where(z < 1, h0, inf), jnp.where(z > 0, h1, inf)),
        jnp.minimum(jnp.where(wc < 1, v0, inf), jnp.where(wc > 0, v1, inf)),
    )
    return kc, km


def _block_tables(rg: ReconGeometry, cp: _CellPrep, gi, b, s, B: int, kcell=None):
    """Per-point factors of the block of slabs (gi, s..s+B-1) whose theta_v bracket is b.

    Returns (F, H, MA, G, J, MD, MAy, MDx): (nt, n, 2, J, K), F, H, MA over (p, jx) and G,
    J, MD over (p, jy); MAy (nt, n, J(jx), K) replaces MA on the row y = 0 (p = 0, jy = 0)
    and MDx (nt, n, J(jy), K) replaces MD on the column x = 0 (p = 0, jx = 0), where the
    slices and corners of weight 0 drop out of the bound; n = B, or 1 where a factor is the
    same for all slots; nt = 1 (hv) or 4 (one per subspace, hv=False; see
    :func:`_block_weights`). hv needs the block's corner factors (:func:`_block_corners`).
    """
    dt = cp.az.dtype
    a = _at(rg.th_a, gi)
    z = _at(rg.th_z, gi).astype(dt)
    if not rg.hv:
        terms = [_at(cp.az, a + da, b + db) for da in (0, 1) for db in (0, 1)]  # (8, 2, J, K)
        tb = [jnp.stack([t[k] for t in terms])[:, None] for k in range(8)]
        return (*tb[:6], tb[6][:, :, 0], tb[7][:, :, 0])
    w = _window(rg.th_z, s, B).astype(dt)
    wb = w.reshape(B, 1, 1, 1, 1)
    Z0 = (1 - z) * _at(cp.az, a, b) + z * _at(cp.az, a + 1, b)  # (4, 2, J, K) at E[b]
    Z1 = (1 - z) * _at(cp.az, a, b + 1) + z * _at(cp.az, a + 1, b + 1)
    T = Z0 + wb * (Z1 - Z0)  # (B, 4, 2, J, K)
    # minima over the subspaces of weight > 0 only
    inf = jnp.asarray(jnp.inf, dt)
    M = None
    for da, ta in ((0, z < 1), (1, z > 0)):
        for db, tw in ((0, w < 1), (1, w > 0)):
            m = jnp.where((ta & tw).reshape(B, 1, 1, 1, 1), _at(cp.mab, a + da, b + db), inf)
            M = m if M is None else jnp.minimum(M, m)  # (B, 4, 2, J, K)
    kc, km = kcell
    k00, k01, k10, k11 = (kc[:, i, None, None] for i in range(4))  # (B, 1, 1, K)
    m00, m01, m10, m11 = (km[:, i] for i in range(4))  # (B, K)
    x = rg.cl_x.astype(dt)[None, :, :, None]  # (1, 2, J, 1)
    F = T[:, 0] + k00
    H = T[:, 1] + (k01 - k00) + x * (k11 - k10 - k01 + k00)
    Jt = T[:, 3] + (k10 - k00)
    # corner bound: all four corners; without c10, c11 on x = 0, without c01, c11 on y = 0
    k_all = jnp.minimum(jnp.minimum(m00, m01), jnp.minimum(m10, m11))[:, None, None]
    x0 = jnp.zeros((1, 2, M.shape[3], 1), bool).at[0, 0, 0].set(True)  # (p, jx) = (0, 0)
    MA = jnp.minimum(M[:, 0], jnp.where(x0, jnp.minimum(m00, m01)[:, None, None], k_all))
    k_y0 = jnp.minimum(m00, m10)[:, None]  # (B, 1, K)
    MAy = jnp.minimum(M[:, 1, 0], jnp.where(x0[:, 0], m00[:, None], k_y0))  # (B, J, K)
    return (F[None], H[None], MA[None], T[:, 2][None], Jt[None], M[:, 2][None],
            MAy[None], M[:, 3, 0][None])


def _block_weights(rg: ReconGeometry, gi, s, B: int, dt):
    """hv=False: the elevation weight (4, B) of each subspace term of each slot; else None."""
    if rg.hv:
        return None
    z = _at(rg.th_z, gi).astype(dt)
    w = _window(rg.th_z, s, B).astype(dt)
    return jnp.stack([(1 - z) * (1 - w), (1 - z) * w, z * (1 - w), z * w])


def _cell_values(tb, wt, y, x, k):
    """Reconstruction at the points with jx = k of a block: (B, 2, J(jy), K)."""
    F, H, MA, G, Jt, MD, MAy, MDx = tb
    yy = y[None, :, :, None]
    xx = x[:, k][None, :, None, None]
    J = y.shape[1]
    row0 = jnp.zeros((1, 2, J, 1), bool).at[0, 0, 0].set(True)  # y = 0: (p, jy) = (0, 0)
    p0 = jnp.zeros((1, 2, 1, 1), bool).at[0, 0].set(True)
    out = None
    for t in range(F.shape[0]):
        r = F[t][:, :, k, None] + G[t] + yy * H[t][:, :, k, None] + xx * Jt[t]
        ma = jnp.where(row0, MAy[t][:, k, None, None], MA[t][:, :, k, None])
        md = jnp.where(p0, MDx[t][:, None], MD[t]) if k == 0 else MD[t]  # x = 0: (p, jx) = (0, 0)
        v = jnp.maximum(r, jnp.minimum(ma, md))
        if wt is not None:
            v = wt[t].reshape(-1, 1, 1, 1) * v
        out = v if out is None else out + v
    return out


def _block_values(rg, tb, wt):
    """Dense reconstruction of a block from its factors, cell layout (B, 2, J, J, K)."""
    dt = tb[0].dtype
    y, x = rg.cl_y.astype(dt), rg.cl_x.astype(dt)
    return jnp.stack([_cell_values(tb, wt, y, x, k) for k in range(y.shape[1])], 3)


def _block_err(rg, tb, wt, inv, tf: ValueTransform):
    """Per slot of a block, the sum of |rec * inv - 1| (B,); inv (B, 2, J, J, K); rec is
    the block's values mapped back by ``tf``."""
    dt = tb[0].dtype
    y, x = rg.cl_y.astype(dt), rg.cl_x.astype(dt)
    acc = None
    # The jx axis is summed here, term by term, so that the whole per-point computation is
    # one XLA loop fusion (vectorised over the contiguous cell and channel axes) writing a
    # J-times smaller array; a reduction fused with it would run XLA's scalar reduction
    # loop instead, several times slower.
    for k in range(y.shape[1]):
        rec = tf.inverse(_cell_values(tb, wt, y, x, k))
        e = jnp.abs(rec * inv[:, :, :, k].astype(dt) - 1)
        acc = e if acc is None else acc + e
    # An identity (a select) that YNNPACK cannot take keeps the fusion above with XLA;
    # YNNPACK then does only the final reduction, at memory speed.
    acc = jnp.where(jnp.isnan(acc), jnp.nan, acc)
    return acc.sum(axis=(1, 2, 3))


def _scan_blocks(rg: ReconGeometry, cp: _CellPrep, body, init):
    """Run ``body(tb, wt, block, acc) -> (acc, y)`` over all blocks (see :func:`_blocks`);
    returns (acc, ys, rows), rows (ns, B, J, K) the row y = 0 of the first ns blocks
    (:func:`_row0_values`, for :func:`_special_values`).

    A software pipeline: block i is consumed, then the factors of block i + 1 are formed and
    the corner factors of block i + 2 computed, each travelling to the next step in the scan
    carry. That keeps them materialised: XLA would otherwise fuse each stage into the
    next and redo it for every element there (18 to 160 times over). The scan starts at
    i = -2 from zeros, so the stages are traced (and compiled) once, in the loop; the two
    extra steps' outputs are dropped.

    ``body`` also runs on the theta_i = 0 blocks and, in the two extra steps, on zero tables
    with the first of them: blocks without a valid slot (g0 = g1 = 0). Their ``y`` is
    dropped, but ``acc`` is kept, so a body that accumulates must leave out the slots outside
    [g0, g1), as :func:`reconstruct_grid`'s does.
    """
    B, _, blocks, _, _, ns = _blocks(rg)
    nb = blocks[0].shape[0]
    dt = cp.az.dtype
    blk = lambda i: tuple(_at(v, jnp.clip(i, 0, nb - 1)) for v in blocks)  # noqa: E731

    def corners(i):
        return _block_corners(rg, cp, *blk(i)[:3], B) if rg.hv else None

    def tables(i, kcell):
        return _block_tables(rg, cp, *blk(i)[:3], B, kcell)

    def step(carry, i):
        tb, kcell, rows, acc = carry
        bl = blk(i)
        wt = _block_weights(rg, bl[0], bl[2], B, dt)
        acc, y = body(tb, wt, bl, acc)
        r0 = _row0_values(rg, tb, wt)
        k = jnp.where((i >= 0) & (i < ns), i, ns)
        rows = lax.dynamic_update_index_in_dim(rows, r0, k, 0, allow_negative_indices=False)
        # A zero that XLA cannot see through, computed from block i's result: forming the
        # next factors then waits for block i to be consumed, so they overwrite the carry in
        # place. Without it XLA copies every carried table twice per step (1.4 GB per call,
        # 40 % of the loop's time, measured with jax.profiler).
        done = jax.tree.leaves((y, acc))[:1] + [_at(rows, k)]  # block i's result and its row
        d = sum(v.ravel()[0] for v in done) * 0
        d = jnp.where(d == d, d, 0).astype(jnp.int32)
        nxt = tables(i + 1 + d, kcell), corners(i + 2 + d)
        return (*nxt, rows, acc), y

    shapes = jax.eval_shape(lambda: (tables(0, corners(0)), corners(1)))
    tb0, kc0 = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    rows = jnp.zeros((ns + 1, B, rg.cl_x.shape[1], cp.az.shape[-1]), dt)  # the last: the others'
    (_, _, rows, acc), ys = lax.scan(step, (tb0, kc0, rows, init), jnp.arange(-2, nb))
    return acc, jax.tree.map(lambda y: y[2:], ys), rows[:ns]


def _blocks(rg: ReconGeometry):
    """Blocks (gi, b, s, g0, g1) as int32 arrays (slots s + i, valid where g0 <= s + i < g1):
    first the ns blocks of theta_i = 0 whose row y = 0 gives the collapsed slabs (one per run
    of theta_v brackets and one for theta_v = 0, see :func:`_special_values`; no valid slot),
    then those of the slabs with theta_i, theta_v > 0; for each such slab (gi, gv) its
    (block, slot); and ns."""
    G = rg.theta.shape[0]
    B, runs = _runs(rg)
    sp = np.array([(0, b, s, 0, 0) for b, _, _, s in runs] + [(0, 0, 0, 0, 0)]).T
    ns = sp.shape[1]
    gi = np.repeat(np.arange(1, G), len(runs))
    b, g0, g1, s = (np.tile([r[i] for r in runs], G - 1) for i in range(4))
    blk = np.zeros((G - 1, G - 1), np.int64)
    slot = np.zeros((G - 1, G - 1), np.int64)
    for r, (_, r0, r1, s0) in enumerate(runs):
        blk[:, r0 - 1 : r1 - 1] = (ns + np.arange(G - 1) * len(runs) + r)[:, None]
        slot[:, r0 - 1 : r1 - 1] = np.arange(r0, r1) - s0
    as32 = lambda v: device_array(v, jnp.int32)  # noqa: E731
    blocks = tuple(as32(np.concatenate([c, v])) for c, v in zip(sp, (gi, b, s, g0, g1)))
    return B, runs, blocks, blk, slot, ns


def _row0_values(rg: ReconGeometry, tb, wt):
    """Reconstruction on the row y = 0 (p = 0, jy = 0) of a block: (B, J(jx), K); the same
    as :func:`_cell_values` there (y = 0, so H drops out and the bound is MAy)."""
    F, H, MA, G, Jt, MD, MAy, MDx = tb
    x = rg.cl_x[0].astype(F.dtype)[None, :, None]  # x of (p = 0, jx)
    jx0 = (jnp.arange(x.shape[1]) == 0)[None, :, None]
    out = 0.0
    for t in range(F.shape[0]):
        r = F[t][:, 0] + G[t][:, 0, 0][:, None] + x * Jt[t][:, 0, 0][:, None]
        md = jnp.where(jx0, MDx[t][:, 0][:, None], MD[t][:, 0, 0][:, None])  # x = 0 at jx = 0
        v = jnp.maximum(r, jnp.minimum(MAy[t], md))
        out = out + (v if wt is None else wt[t][:, None, None] * v)
    return out


def _special_values(rg: ReconGeometry, rows):
    """Values of the slabs with theta_i = 0 or theta_v = 0, where the phi plane collapses
    (see :func:`_collapse`) to one line: theta_i = 0 gives r(phi_i, phi_v) = R(phi_v), theta_v
    = 0 gives R(phi_i). Returns (row (G, N, 3): slabs (0, g) over phi_v; col (G-1, N, 3):
    slabs (g, 0), g > 0, over phi_i). The column is the row by reciprocity (exact).

    R(phi) is the reconstruction at (0, phi, theta_v, phi): on the diagonal phi_i = phi_v,
    the row y = 0 of the cell layout (``cl_diag``), so it comes from the blocks of
    theta_i = 0, one per run of theta_v brackets, and for theta_v = 0 (the point (0, 0))
    one more block starting at slot 0 in bracket 0: the first blocks of :func:`_blocks`,
    whose rows (ns, B, J, K) :func:`_scan_blocks` returns.
    """
    B, runs = _runs(rg)
    G, N = rg.theta.shape[0], rg.n_phi
    vals = rows.reshape(rows.shape[0], B, -1, 3)[:, :, rg.cl_diag]  # (blocks, B, N, 3) over phi
    blk, slot = np.zeros(G, np.int64), np.zeros(G, np.int64)
    for r, (_, g0, g1, s) in enumerate(runs):
        blk[g0:g1], slot[g0:g1] = r, np.arange(g0, g1) - s
    row = vals[blk, slot]  # (G, N, 3); slab (0, 0) is the point (0, 0) for every phi:
    row = row.at[0].set(jnp.broadcast_to(vals[-1, 0, :1], (N, 3)))
    return row, row[1:]


# --------------------------------------------------------------------------- grid evaluation


class PreparedReference(eqx.Module):
    """A reference on the grid prepared for :func:`grid_mre` (:func:`prepare_reference`).

    In the cell layout, ``inv`` holds 1 / ref (0 where ref <= 0 or NaN: left out) of the
    slabs with theta_i, theta_v > 0 as [g_i - 1, g_v - 1, p, jy, jx, (cell, channel)];
    ``inv_row`` the same of the slabs (0, g) as [g, phi_i, (phi_v, channel)] followed by
    the slabs (g > 0, 0) as [g, phi_v, (phi_i, channel)]. Otherwise ``inv`` is the reference
    itself [G, G, P, 3] and ``inv_row`` is None.
    ``n_ok``/``n_out`` (G, G) count the points used / left out of every slab.
    """

    inv: Array
    inv_row: Array | None
    n_ok: Int[Array, "G G"]
    n_out: Int[Array, "G G"]
    cell: bool = eqx.field(static=True)


def prepare_reference(rg: ReconGeometry, ref) -> PreparedReference:
    """Reorder a reference [theta_i, theta_v, phi_i, phi_v, channel] once for
    :func:`grid_mre` against this geometry (the layout depends on the placement's a_s and
    the grid). Costs about one pass of a gather over the reference; a reference already
    prepared is returned as it is."""
    if isinstance(ref, PreparedReference):
        return ref
    return prepare_reference_jit(rg, device_array(ref))  # a NumPy map is aliased, not copied


def _prepare_reference(rg: ReconGeometry, ref) -> PreparedReference:
    G, N = rg.theta.shape[0], rg.n_phi
    ref = ref.reshape(G, G, N, N, 3)
    ok = ref > 0
    n_ok = ok.sum(axis=(2, 3, 4), dtype=jnp.int32)
    n_out = N * N * 3 - n_ok
    if not rg.fast:
        return PreparedReference(ref.reshape(G, G, N * N, 3), None, n_ok, n_out, False)
    inv = jnp.where(ok, 1.0 / jnp.where(ok, ref, 1.0), 0.0).astype(ref.dtype)
    J, Cn = rg.cl_y.shape[1], rg.cl_corner.shape[1]
    reg = inv[1:, 1:].reshape(G - 1, G - 1, N * N, 3)[:, :, rg.cl_nat]
    reg = reg.reshape(G - 1, G - 1, 2, J, J, Cn * 3)
    # theta_i = 0 slabs as [g, phi_i, (phi_v, channel)], theta_v = 0 ones transposed to
    # [g, phi_v, (phi_i, channel)]: the collapsed value then broadcasts along axis 1
    sp = jnp.concatenate([inv[0], jnp.swapaxes(inv[1:, 0], 1, 2)]).reshape(2 * G - 1, N, N * 3)
    return PreparedReference(reg, sp, n_ok, n_out, True)


prepare_reference_jit = jax.jit(_prepare_reference)

# Bump when _prepare_reference's output changes for the same geometry: prepared references
# cached on disk (slicejax.io.reference.prepared_reference) are keyed by it.
PREPARED_LAYOUT_VERSION = 1


def prepared_layout_key(rg: ReconGeometry) -> str | None:
    """A short key of the layout :func:`prepare_reference` gives on this geometry (it changes
    with the cell layout and with PREPARED_LAYOUT_VERSION), or None when there is no cell
    layout (the prepared reference is then the reference itself)."""
    if not rg.fast:
        return None
    h = hashlib.sha1(f"v{PREPARED_LAYOUT_VERSION}-{rg.theta.shape[0]}-{rg.n_phi}-{rg.cl_y.shape}".encode())
    h.update(np.asarray(rg.cl_nat, np.int32).tobytes())
    return h.hexdigest()[:12]


def reconstruct_grid(
    rg: ReconGeometry, measured, values, interp: str = DEFAULT_INTERP, transform: ValueTransform | None = None
) -> Float[Array, "G G N N 3"]:
    """The dense BRDF on the grid, [theta_i, theta_v, phi_i, phi_v, channel]; with a
    ``transform``, interpolated in its domain and mapped back."""
    tf = transform or _IDENTITY
    tabs = slice_tables(rg, measured, tf.forward(values), interp)
    G, N = rg.theta.shape[0], rg.n_phi
    if not rg.fast:
        out = lax.map(lambda gi: tf.inverse(reconstruct_slab(rg, tabs, gi)), jnp.arange(G))
        return out.reshape(G, G, N, N, 3)
    cp = _cell_prep(rg, tabs)
    B = _runs(rg)[0]
    Q = N * N

    def body(tb, wt, blk, out):
        gi, _, s, g0, g1 = blk
        v = tf.inverse(_block_values(rg, tb, wt)).reshape(B, Q, 3)[:, rg.cl_pos]  # natural order
        g = s + jnp.arange(B)[:, None, None]
        at = (gi, s, jnp.zeros_like(s), jnp.zeros_like(s))
        old = lax.dynamic_slice(out, at, (1, B, Q, 3))[0]
        v = jnp.where((g >= g0) & (g < g1), v, old)
        return lax.dynamic_update_slice(out, v[None], at), None

    out, _, rows = _scan_blocks(rg, cp, body, jnp.zeros((G, G, Q, 3), cp.az.dtype))
    row, col = (tf.inverse(v) for v in _special_values(rg, rows))
    # theta_i = 0: R(phi_v) along phi_i; theta_v = 0: R(phi_i) along phi_v
    out = out.at[0].set(jnp.broadcast_to(row[:, None], (G, N, N, 3)).reshape(G, Q, 3))
    out = out.at[1:, 0].set(jnp.broadcast_to(col[:, :, None], (G - 1, N, N, 3)).reshape(G - 1, Q, 3))
    return out.reshape(G, G, N, N, 3)


def grid_mre(rg: ReconGeometry, measured, values, ref, interp: str = DEFAULT_INTERP,
             transform: ValueTransform | None = None):
    """MRE terms of the reconstruction against a reference on the grid, a block of slabs at
    a time so the reconstruction is never held whole.

    Args:
        rg: the geometry.
        measured, values: the sampler state's mask and values.
        ref: the reference [theta_i, theta_v, phi_i, phi_v, 3], or better, the same prepared
            once by :func:`prepare_reference` (else it is prepared on every call).
        interp: "linear" or "pchip".
        transform: interpolate in this value domain (None: the values themselves).

    Returns:
        Per-slab arrays (G, G): sum of relative errors, points used, points left out
        (reference <= 0). Sum them on the host in float64 (:func:`mre_from_terms`): one
        float32 accumulator over 163 M terms would lose digits.
    """
    if not isinstance(ref, PreparedReference):
        ref = _prepare_reference(rg, ref)
    tf = transform or _IDENTITY
    tabs = slice_tables(rg, measured, tf.forward(values), interp)
    G = rg.theta.shape[0]
    if not ref.cell:
        def slab(gi):
            r = ref.inv[gi]  # (G, P, 3): here the reference itself
            rec = tf.inverse(reconstruct_slab(rg, tabs, gi)).astype(r.dtype)
            ok = r > 0
            return jnp.where(ok, jnp.abs(r - rec) / jnp.where(ok, r, 1.0), 0.0).sum(axis=(1, 2))

        return lax.map(slab, jnp.arange(G)), ref.n_ok, ref.n_out
    cp = _cell_prep(rg, tabs)
    dt = cp.az.dtype
    B, _, _, blk, slot, _ = _blocks(rg)

    def body(tb, wt, bl, acc):
        gi, _, s, _, _ = bl
        inv = _window(ref.inv, (jnp.maximum(gi - 1, 0), jnp.maximum(s - 1, 0)), (1, B))[0]
        return acc, _block_err(rg, tb, wt, inv, tf)

    _, s_blk, rows = _scan_blocks(rg, cp, body, ())  # (blocks, B)
    s_reg = s_blk[blk, slot]  # (G-1, G-1)
    row, col = _special_values(rg, rows)
    # theta_i = 0 / theta_v = 0 slabs: the collapsed value is constant along phi_i / phi_v
    N = rg.n_phi
    sp = tf.inverse(jnp.concatenate([row, col])).reshape(2 * G - 1, 1, N * 3)
    inv_sp = ref.inv_row.astype(dt)
    f = next(f for f in (18, 15, 12, 10, 9, 6, 5, 4, 3, 2, 1) if N % f == 0)
    inv_sp = inv_sp.reshape(2 * G - 1, N // f, f, N * 3)
    acc = sum(jnp.abs(sp * inv_sp[:, :, k] - 1) for k in range(f))  # as in _block_err
    s_sp = jnp.where(jnp.isnan(acc), jnp.nan, acc).sum(axis=(1, 2))
    s_row, s_col = s_sp[:G], s_sp[G:]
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
    structure: SliceStructure, measured, values, dirs_deg, interp: str = DEFAULT_INTERP,
    transform: ValueTransform | None = None,
) -> np.ndarray:
    """Reconstruction at arbitrary direction pairs (N, 4) in degrees (the term-by-term
    reference of :mod:`slicejax.pointwise`). Returns (N, 3)."""
    from slicejax.pointwise import point_geometry, reconstruct_at_jit

    pg = point_geometry(structure, dirs_deg)
    return np.asarray(reconstruct_at_jit(pg, jnp.asarray(measured), jnp.asarray(values), interp, transform))


reconstruct_grid_jit = backend_jit(reconstruct_grid, static_argnames=("interp",), persist=True)
grid_mre_jit = backend_jit(grid_mre, static_argnames=("interp",), persist=True)
