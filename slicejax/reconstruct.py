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
from slicejax.metrics import mre_terms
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
    :func:`recon_geometry`)."""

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
    e_n: int = eqx.field(static=True)
    a_n: int = eqx.field(static=True)
    n_targets: int = eqx.field(static=True)
    hv: bool = eqx.field(static=True)
    a_s: float = eqx.field(static=True)


def recon_geometry(structure: SliceStructure, grid: Grid) -> ReconGeometry:
    """Precompute the static index arrays of a placement on a grid (host, NumPy)."""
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
    return ReconGeometry(
        elev=jnp.asarray(structure.elev),
        az_u=jnp.asarray(structure.az_u.reshape(-1, M_az), jnp.int32),
        az_t=jnp.asarray(structure.az_t),
        az_targets=jnp.asarray(targets),
        h_u=jnp.asarray(h_u, jnp.int32),
        h_t=jnp.asarray(h_t),
        corner_u=jnp.asarray(structure.corner_u, jnp.int32),
        swap=jnp.asarray(structure.swap, jnp.int32),
        theta=jnp.asarray(grid.theta),
        th_a=jnp.asarray(th_a),
        th_z=jnp.asarray(th_z),
        ax_idx=jnp.asarray(ax_idx, jnp.int32),
        dg_idx=jnp.asarray(dg_idx, jnp.int32),
        y=jnp.asarray(y),
        x=jnp.asarray(x),
        corners=jnp.asarray(corners, jnp.int32),
        variant=jnp.asarray(
            (grid.theta[:, None] == 0) * 1 + (grid.theta[None, :] == 0) * 2, jnp.int32
        ),
        e_n=e_n,
        a_n=a_n,
        n_targets=T,
        hv=bool(p.hv and M_h),
        a_s=float(p.a_s),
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


# --------------------------------------------------------------------------- grid evaluation


def _gather(tab, idx):
    """tab (G, K, 3) at per-row indices idx (G, P) -> (G, P, 3)."""
    return jnp.take_along_axis(tab, idx[..., None], axis=1)


def _bilinear(c00, c01, c10, c11, x, y):
    """Eq. (1): corners c[x̄ȳ] (G, P, 3), weights (G, P)."""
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


def reconstruct_grid(
    rg: ReconGeometry, measured, values, interp: str = "linear"
) -> Float[Array, "G G N N 3"]:
    """The dense BRDF on the grid, [theta_i, theta_v, phi_i, phi_v, channel]."""
    tabs = slice_tables(rg, measured, values, interp)
    G = rg.theta.shape[0]
    n_phi = int(round(np.sqrt(rg.y.shape[1])))
    out = lax.map(lambda gi: reconstruct_slab(rg, tabs, gi), jnp.arange(G))
    return out.reshape(G, G, n_phi, n_phi, 3)


def grid_mre(rg: ReconGeometry, measured, values, ref, interp: str = "linear"):
    """MRE terms of the reconstruction against a reference on the grid ``ref``
    [theta_i, theta_v, phi_i, phi_v, 3], one theta_i slab at a time so the reconstruction is
    never held whole.

    Returns per-slab arrays (G,): sum of relative errors, points used, points left out
    (reference <= 0). Sum them on the host in float64: one float32 accumulator over 163 M
    terms would lose digits.
    """
    tabs = slice_tables(rg, measured, values, interp)
    G = rg.theta.shape[0]
    ref = ref.reshape(G, G, -1, 3)
    return lax.map(
        lambda gi: mre_terms(ref[gi], reconstruct_slab(rg, tabs, gi).astype(ref.dtype)),
        jnp.arange(G),
    )


def mre_from_terms(terms) -> tuple[float, int]:
    """(MRE in percent, points left out) from :func:`grid_mre`'s per-slab terms."""
    s, n, e = (np.asarray(t, np.float64) for t in terms)
    return 100.0 * float(s.sum()) / max(float(n.sum()), 1.0), int(e.sum())


# --------------------------------------------------------------------------- point evaluation


def reconstruct_points(
    structure: SliceStructure, measured, values, dirs_deg, interp: str = "linear"
) -> np.ndarray:
    """Reconstruction at arbitrary direction pairs (N, 4) in degrees (the term-by-term
    reference of :mod:`slicejax.pointwise`). Returns (N, 3)."""
    from slicejax.pointwise import point_geometry, reconstruct_at_jit

    pg = point_geometry(structure, dirs_deg)
    return np.asarray(reconstruct_at_jit(pg, jnp.asarray(measured), jnp.asarray(values), interp))


reconstruct_grid_jit = jax.jit(reconstruct_grid, static_argnames=("interp",))
grid_mre_jit = jax.jit(grid_mre, static_argnames=("interp",))
