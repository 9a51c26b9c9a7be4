"""Barycentric interpolation of uniformly sampled direction pairs (paper Sec. 7.1, Ref. [14]).

The H directions of a scheme are triangulated on the sphere: the spherical Delaunay
triangulation, which is the convex hull of the unit vectors (scipy.spatial.ConvexHull). To
close the hull below the cap, an auxiliary vertex S = (0, 0, -1) is added; the hull facets
that touch S are exactly the spherical Delaunay triangles outside the cap (stereographic
projection from S maps the hull facets to the planar Delaunay triangles, the property the
tests check against scipy.spatial.Delaunay).

A direction omega lies in the facet its ray from the origin leaves the hull through (the
origin is inside the hull): the facet maximising (n . omega) / d over facet planes
n . x = d. Its weights are the barycentric coordinates of the ray's intersection with the
flat facet, w = T^-1 omega normalised to sum 1 (T = the facet's vertex matrix): rotation
invariant, non-negative inside the facet, 1 at a vertex, linear along every great-circle
edge. Grid directions on theta = theta_max between two boundary directions lie just
outside the cap triangles (the great-circle edge bulges towards the pole), so they land in
a facet touching S; S's weight is dropped and the other two renormalised, which
interpolates along the boundary ring between its two neighbours.

For a direction pair, r(omega_i, omega_v) = sum_a sum_b w_a(omega_i) w_b(omega_v) F[a, b]
with F the symmetric sample matrix (each reciprocal sample serves (a, b) and (b, a)). On the
grid this is W F W^T with W the sparse (G N, H) weight matrix (3 non-zeros a row).

Angles in degrees; values in 1/sr.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import ConvexHull

from slicejax.baselines import _separable
from slicejax.baselines.schemes import Scheme, sample_matrix
from slicejax.grid import Grid
from slicejax.method import Reconstruction
from slicejax.metrics import Score, grid_score

__all__ = ["Triangulation", "triangulate", "unit_vectors", "weights", "weight_matrix",
           "Barycentric", "fit"]


def unit_vectors(directions: np.ndarray) -> np.ndarray:
    """(M, 3) unit vectors of (M, 2) directions (theta, phi) in degrees."""
    d = np.deg2rad(np.asarray(directions, np.float64).reshape(-1, 2))
    st = np.sin(d[:, 0])
    return np.stack([st * np.cos(d[:, 1]), st * np.sin(d[:, 1]), np.cos(d[:, 0])], axis=1)


@dataclass(frozen=True, eq=False)
class Triangulation:
    """Spherical triangulation of H directions closed by the auxiliary vertex S (index H).

    Attributes:
        vertices: (H, 3) unit vectors.
        simplices: (T, 3) vertex indices of the hull facets; index H is S.
        normals: (T, 3) outward facet normals.
        offsets: (T,) facet plane distances from the origin (> 0).
        inverses: (T, 3, 3) inverse vertex matrices (columns = facet vertices).
    """

    vertices: np.ndarray
    simplices: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray
    inverses: np.ndarray

    @property
    def H(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def triangles(self) -> np.ndarray:
        """(T', 3) the triangles of the cap: facets not touching S."""
        return self.simplices[(self.simplices < self.H).all(axis=1)]


def triangulate(directions: np.ndarray) -> Triangulation:
    """Spherical Delaunay triangulation of (H, 2) directions (theta, phi) in degrees.

    The directions must lie in the open upper hemisphere's closure minus the south pole
    (theta < 180) and be distinct.
    """
    V = unit_vectors(directions)
    pts = np.vstack([V, [[0.0, 0.0, -1.0]]])
    hull = ConvexHull(pts)
    simp = hull.simplices.astype(np.int64)
    if len(np.unique(simp)) != len(pts):
        raise ValueError("some directions are not vertices of the hull (duplicates?)")
    normals = hull.equations[:, :3]
    offsets = -hull.equations[:, 3]  # qhull: n.x + c <= 0 inside, so d = -c > 0
    if not (offsets > 0).all():
        raise ValueError("the origin is not inside the hull: the directions do not surround the pole")
    T = pts[simp].transpose(0, 2, 1)  # columns are the facet's vertices
    return Triangulation(V, simp, normals, offsets, np.linalg.inv(T))


def weights(tri: Triangulation, directions: np.ndarray, chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric weights of (Q, 2) directions (theta, phi) in degrees.

    Returns:
        (idx, w): (Q, 3) int64 vertex indices in 0..H-1 and (Q, 3) float64 weights,
        non-negative, summing to 1.
    """
    P = unit_vectors(directions)
    Q = len(P)
    idx = np.empty((Q, 3), np.int64)
    w = np.empty((Q, 3))
    scale = tri.normals / tri.offsets[:, None]
    for s in range(0, Q, chunk):
        p = P[s:s + chunk]
        f = np.argmax(p @ scale.T, axis=1)  # the facet the ray leaves through
        ws = np.einsum("qij,qj->qi", tri.inverses[f], p)
        ii = tri.simplices[f].copy()
        aux = ii == tri.H
        ws[aux] = 0.0  # S is not a sample: drop it and renormalise (boundary ring)
        ii[aux] = 0
        ws = np.maximum(ws, 0.0)  # rounding on edges only; a located ray has ws >= 0
        ws /= ws.sum(axis=1, keepdims=True)
        idx[s:s + chunk], w[s:s + chunk] = ii, ws
    return idx, w


def weight_matrix(tri: Triangulation, directions: np.ndarray) -> sp.csr_matrix:
    """The sparse (Q, H) matrix of barycentric weights of (Q, 2) directions in degrees."""
    idx, w = weights(tri, directions)
    Q = len(idx)
    return sp.csr_matrix((w.ravel(), idx.ravel(), np.arange(0, 3 * Q + 1, 3)), shape=(Q, tri.H))


class Barycentric(Reconstruction):
    """A barycentric interpolant of one scheme's samples.

    Attributes:
        triangulation: of the scheme's directions.
        F: (H, H, C) symmetric sample matrix, 1/sr.
    """

    triangulation: Triangulation
    F: np.ndarray

    def __call__(self, pairs: np.ndarray) -> np.ndarray:
        """Values (P, C) at (P, 4) direction pairs (theta_i, phi_i, theta_v, phi_v), degrees."""
        pairs = np.asarray(pairs, np.float64).reshape(-1, 4)
        ii, wi = weights(self.triangulation, pairs[:, :2])
        iv, wv = weights(self.triangulation, pairs[:, 2:])
        vals = self.F[ii[:, :, None], iv[:, None, :]]  # (P, 3, 3, C)
        return np.einsum("pk,pl,pklc->pc", wi, wv, vals)

    def _weights(self, grid: Grid) -> sp.csr_matrix:
        return weight_matrix(self.triangulation, _separable.grid_directions(grid))

    def on_grid(self, grid: Grid, dtype=np.float32, out: np.ndarray | None = None) -> np.ndarray:
        """The interpolant on the whole grid, (G, G, N, N, C) [theta_i, theta_v, phi_i, phi_v, c].

        Args:
            out: optional buffer to fill (see ``_separable.evaluate_grid``).
        """
        return _separable.evaluate_grid(self._weights(grid), self.F, grid, dtype=dtype, out=out)

    def score(self, reference: np.ndarray, grid: Grid, *, mre_only: bool = False, dtype=np.float32) -> Score:
        """MRE and log-RMSE against ``reference`` on ``grid``; with ``mre_only`` slab by
        slab, the grid never held whole."""
        if mre_only:
            return _separable.grid_mre(self._weights(grid), self.F, reference, grid, dtype=dtype)
        return grid_score(reference, self.on_grid(grid, dtype), grid.theta)


def fit(scheme: Scheme, values: np.ndarray) -> Barycentric:
    """The barycentric interpolant of ``values`` (n, C) measured at ``scheme.pairs()``."""
    return Barycentric(triangulate(scheme.directions), sample_matrix(values, scheme.H))
