"""What both grid kernels (:mod:`.gather`, :mod:`.cells`) share: every slice interpolated
once at the positions the evaluation grid needs (:func:`slice_tables`, from the
:class:`SliceGeometry` of a placement on a grid), and where each point of the grid's phi
plane reads those tables (:func:`phi_plane`, host arrays).

Along an axial/diagonal row the table holds the values at phi_v = alpha / 2 + i * phi_step / 2
(mod 360), i < T: every grid point's projection onto a slice of its cell falls on one. In a
lattice rotated by phi_0 (lattice coordinates phi - phi_0) a grid point's projection onto an
axial slice moves by -phi_0 (its ``w = phi_i + phi_v`` by -2 phi_0) and onto a diagonal slice
not at all (``u = phi_v - phi_i`` is unchanged): axial rows start at alpha / 2 - phi_0.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from slicejax._jit import device_array
from slicejax.grid import Grid
from slicejax.interp1d import eval_rows, grid_interval, prepare_rows
from slicejax.reconstruct.lattice import brackets, collapse, lattice_cells, point_lut
from slicejax.slices import SliceStructure

__all__ = ["SliceGeometry", "slice_geometry", "SliceTables", "slice_tables", "PhiPlane", "phi_plane"]


class SliceGeometry(eqx.Module):
    """The slices of one placement and the evaluation grid's elevations (device arrays;
    build with :func:`slice_geometry`): the common part of both kernels' geometry."""

    az_u: Int[Array, "Raz Maz"]  # all axial/diagonal rows, (a, b, type, k) flattened
    az_t: Float[Array, " Maz"]
    az_targets: Float[Array, "Raz T"]  # phi_v of the T table entries of each row
    az_j: Int[Array, "Raz T"]  # their grid intervals along the row
    h_u: Int[Array, "Rh Mh"]  # all horizontal rows, (a, c) flattened
    h_t: Float[Array, " Mh"]
    h_j: Int[Array, " G"]  # grid interval of each theta of the grid along a horizontal row
    corner_u: Int[Array, "E E C"]
    swap: Int[Array, " C"]  # the reciprocal image of each intersection point
    theta: Float[Array, " G"]
    th_a: Int[Array, " G"]  # elevation bracket and weight of each theta of the grid
    th_z: Float[Array, " G"]
    e_n: int = eqx.field(static=True)
    a_n: int = eqx.field(static=True)
    n_targets: int = eqx.field(static=True)
    hv: bool = eqx.field(static=True)
    n_phi: int = eqx.field(static=True)


def _table_step(grid: Grid) -> tuple[float, int]:
    """Spacing and number T of the table entries along an axial/diagonal row."""
    dt = grid.phi_step / 2.0
    return dt, int(round(360.0 / dt))


def slice_geometry(structure: SliceStructure, grid: Grid) -> SliceGeometry:
    """The :class:`SliceGeometry` of a placement on a grid (host, NumPy)."""
    p = structure.placement
    a_n, e_n = p.a_n, len(structure.elev)
    M_az = structure.az_u.shape[-1]
    dt, T = _table_step(grid)
    rows = np.arange(e_n * e_n * 2 * a_n)
    offset = (rows % a_n) * p.a_s / 2.0
    if p.phi_0:
        offset = offset - np.where((rows // a_n) % 2 == 0, p.phi_0, 0.0)
    targets = np.mod(offset[:, None] + np.arange(T)[None, :] * dt, 360.0)
    th_a, th_z = brackets(grid.theta, structure.elev)
    M_h = structure.h_u.shape[-1]
    h_u = structure.h_u.reshape(-1, M_h) if M_h else np.zeros((1, 1), np.int32)
    h_t = structure.h_t if M_h else np.zeros(1)
    theta = grid.theta
    return SliceGeometry(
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
        e_n=e_n,
        a_n=a_n,
        n_targets=T,
        hv=bool(p.hv and M_h),
        n_phi=len(grid.phi),
    )


class PhiPlane(NamedTuple):
    """Per point of the grid's phi plane (flattened phi_i * n_phi + phi_v), in four variants
    V (theta_i = 0: +1, theta_v = 0: +2; :func:`.lattice.collapse`), host arrays: the flat
    table indices of its axial (``ax_idx``) and diagonal (``dg_idx``) values in a (2 a_n T)
    table of one subspace, its weights y, x and its cell's corner points (00, 01, 10, 11)."""

    ax_idx: np.ndarray  # (2, V, P)
    dg_idx: np.ndarray  # (2, V, P)
    y: np.ndarray  # (V, P)
    x: np.ndarray  # (V, P)
    corners: np.ndarray  # (4, V, P)


def phi_plane(structure: SliceStructure, grid: Grid) -> PhiPlane:
    """The :class:`PhiPlane` of a placement on a grid (host, NumPy)."""
    p = structure.placement
    a_n = p.a_n
    dt, T = _table_step(grid)
    lut = point_lut(structure)
    pi, pv = np.meshgrid(grid.phi, grid.phi, indexing="ij")
    # four variants of the phi plane: (theta_i = 0?, theta_v = 0?) -> index 1 * ti0 + 2 * tv0
    one = np.ones(pi.size)
    var = [collapse(one * ti, pi.ravel(), one * tv, pv.ravel()) for tv in (1, 0) for ti in (1, 0)]
    pi = np.stack([v[0] for v in var])
    pv = np.stack([v[1] for v in var])
    k, t_ax, m, t_dg, y, x, corners = lattice_cells(pi, pv, p.a_s, lut, p.phi_0)
    off_k = k * p.a_s / 2.0 - p.phi_0 if p.phi_0 else k * p.a_s / 2.0
    off_m = m * p.a_s / 2.0
    i_ax = np.round(np.mod(t_ax - off_k, 360.0) / dt).astype(np.int64) % T
    i_dg = np.round(np.mod(t_dg - off_m, 360.0) / dt).astype(np.int64) % T
    ax_idx = (0 * a_n + k) * T + i_ax  # index into a (2 * a_n * T) table of one subspace
    dg_idx = (1 * a_n + m) * T + i_dg
    return PhiPlane(ax_idx, dg_idx, y, x, corners)


class SliceTables(NamedTuple):
    """Slice values on the grid's needs: ``az`` (E, E, 2 a_n T, 3) axial/diagonal rows at
    their table entries; ``h`` (E, C, G, 3) horizontal rows at the grid's thetas;
    ``corner`` (E, E, C, 3) intersection samples."""

    az: Float[Array, "E E AT 3"]
    h: Float[Array, "E C G 3"]
    corner: Float[Array, "E E C 3"]


def slice_tables(
    sg: SliceGeometry, measured: Bool[Array, " U"], values: Float[Array, "U 3"], interp: str
) -> SliceTables:
    """Interpolate every slice at the positions the grid needs."""
    E, a_n, T = sg.e_n, sg.a_n, sg.n_targets
    prep = prepare_rows(sg.az_u, sg.az_t, True, measured, values, interp)
    R = sg.az_u.shape[0]
    az = eval_rows(prep, jnp.arange(R)[:, None], sg.az_targets, sg.az_j).reshape(E, E, 2 * a_n * T, 3)
    C = sg.swap.shape[0]
    if sg.hv:
        hp = prepare_rows(sg.h_u, sg.h_t, False, measured, values, interp)
        h = eval_rows(hp, jnp.arange(sg.h_u.shape[0])[:, None], sg.theta[None, :], sg.h_j[None, :])
        h = h.reshape(E, C, -1, 3)
    else:
        h = jnp.zeros((E, C, sg.theta.shape[0], 3), values.dtype)
    return SliceTables(az, h, values[sg.corner_u])
