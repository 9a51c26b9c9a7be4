"""The slice lattice of a placement, on the host (NumPy): elevation brackets, the cell of the
(u, w) lattice a direction pair falls in with its slices and corners, and the theta = 0
collapse (docs/reconstruction.md, "Coordinates" and property 4).

What the pointwise formula (:mod:`.pointwise`) and the grid kernels' geometry
(:mod:`.tables`, :mod:`.cells`) are built from; it imports nothing of the package.
"""

from __future__ import annotations

import numpy as np

from slicejax.slices import SliceStructure

__all__ = ["brackets", "lattice_cells", "collapse", "point_lut"]


def brackets(theta: np.ndarray, elev: np.ndarray):
    """Elevation bracket index a and weight z of each theta (degrees)."""
    theta = np.clip(np.asarray(theta, np.float64), elev[0], elev[-1])
    a = np.clip(np.searchsorted(elev, theta, side="right") - 1, 0, len(elev) - 2)
    z = (theta - elev[a]) / (elev[a + 1] - elev[a])
    return a.astype(np.int32), z


def lattice_cells(phi_i, phi_v, a_s: float, lut: np.ndarray, phi_0: float = 0.0):
    """Cell of the slice lattice of each (phi_i, phi_v) (degrees, any shape; the lattice
    rotated by ``phi_0``: targets t0, t1, s0, s1 are in lattice coordinates, phi - phi_0).

    Returns the axial slice numbers (k0, k1) and target phi_v on them (t0, t1), the
    diagonal ones (m0, m1, s0, s1), the weights y (between axial) and x (between diagonal)
    and the corner point indices c[x̄ȳ] in order (00, 01, 10, 11) (``lut`` from
    :func:`point_lut`).
    """
    a_n = int(round(360.0 / a_s))
    phi_i, phi_v = np.asarray(phi_i, np.float64), np.asarray(phi_v, np.float64)
    if phi_0:
        phi_i, phi_v = phi_i - phi_0, phi_v - phi_0
    phi_i = np.mod(phi_i, 360.0)
    phi_v = np.mod(phi_v, 360.0)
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


def collapse(theta_i, phi_i, theta_v, phi_v):
    """At theta = 0 the azimuth is meaningless (decision 1); the reconstruction then puts the
    query on a slice: phi_i := phi_v where theta_i = 0, phi_v := phi_i where theta_v = 0, and
    both 0 where both are. The rule is symmetric, so reconstruction stays reciprocal."""
    ti0 = np.abs(theta_i) < 1e-9
    tv0 = np.abs(theta_v) < 1e-9
    pi = np.where(ti0, np.where(tv0, 0.0, phi_v), phi_i)
    pv = np.where(tv0, np.where(ti0, 0.0, phi_i), phi_v)
    return pi, pv


def point_lut(structure: SliceStructure) -> np.ndarray:
    """Index of the intersection point at each (phi_i, phi_v) of the lattice of step a_s / 2,
    -1 where there is none (how :func:`lattice_cells` finds a cell's corners)."""
    a_n = structure.placement.a_n
    half = structure.placement.a_s / 2.0
    lut = np.full((2 * a_n, 2 * a_n), -1, np.int32)
    q = np.round(structure.points / half).astype(np.int64)
    lut[q[:, 0], q[:, 1]] = np.arange(len(q))
    return lut
