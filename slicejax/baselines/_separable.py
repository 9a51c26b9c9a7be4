"""Separable evaluation on the grid, shared by both baselines.

Both interpolants have the form

    r(omega_i, omega_v)[c] = sum_a sum_b M(omega_i)[a] * Core[a, b, c] * M(omega_v)[b] + offset[c]

with one per-direction map M (barycentric weights: sparse, 3 non-zeros a row; RBF: the dense
kernel row) and one symmetric H x H core per channel (the sample matrix; the RBF
coefficients). On the grid, the directions omega are the G * N grid directions, so the whole
41 x 41 x 180 x 180 x 3 array is M Core M^T: two matrix products with a 7380 x H matrix
instead of 54 M independent evaluations. Computing it one theta_v slab at a time keeps the
peak memory at the output plus one slab.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import scipy.sparse as sp

from slicejax.grid import Grid
from slicejax.metrics import Score, mre_np

__all__ = ["grid_directions", "slabs", "evaluate_grid", "grid_mre", "evaluate_pairs"]


def grid_directions(grid: Grid) -> np.ndarray:
    """(G * N, 2) grid directions (theta, phi) in degrees, theta-major (row p = iθ * N + iφ)."""
    t, p = np.meshgrid(grid.theta, grid.phi, indexing="ij")
    return np.stack([t.ravel(), p.ravel()], axis=1)


def slabs(M, core: np.ndarray, grid: Grid, offset=None, dtype=np.float32,
          post: Callable[[np.ndarray], None] | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Yield (theta_v index, slab): slab = values[:, iθv], the (G, N, N, C) block
    [theta_i, phi_i, phi_v, c] at one view elevation.

    Why theta_v slabs: with Q[(θv, φv), a, c] = sum_b M[(θv, φv), b] core[b, a, c], one slab is
    M @ Q[θv rows] reshaped, whose rows (θi, φi) and columns (φv, c) already are the memory
    order of values[:, iθv]. The core's symmetry makes this the same product as M Core M^T;
    a theta_i slab would need a (φv, φi) transpose with 12-byte elements, which costs more
    than both products.

    Args:
        M: (G * N, H) per-direction map on ``grid_directions(grid)``: a scipy sparse matrix
            or a dense array.
        core: (H, H, C) symmetric in (a, b).
        grid: the evaluation grid.
        offset: (C,) constant added to every value, or None.
        dtype: dtype of the products and the slabs (float32 halves the memory traffic; the
            reference tabulations are float32 too).
        post: applied in place to each slab after the offset (an inverse value transform).
    """
    G, N = len(grid.theta), len(grid.phi)
    H, _, C = core.shape
    if M.shape != (G * N, H):
        raise ValueError(f"map shape {M.shape} does not match grid ({G * N}) x core ({H})")
    if sp.issparse(M):
        M = M.tocsr().astype(dtype)
    else:
        M = np.ascontiguousarray(M, dtype=dtype)
    Q = np.asarray(M @ core.reshape(H, H * C).astype(dtype)).reshape(G, N, H, C)
    off = None if offset is None else np.asarray(offset, dtype).reshape(1, 1, 1, C)
    for gv in range(G):
        q = np.ascontiguousarray(Q[gv].transpose(1, 0, 2)).reshape(H, N * C)  # [a, (φv, c)]
        s = np.asarray(M @ q).reshape(G, N, N, C)
        if off is not None:
            s += off
        if post is not None:
            post(s)
        yield gv, s


def evaluate_grid(M, core, grid: Grid, offset=None, dtype=np.float32, out: np.ndarray | None = None,
                  post=None) -> np.ndarray:
    """The whole (G, G, N, N, C) array [theta_i, theta_v, phi_i, phi_v, c].

    Args:
        out: optional preallocated array to fill. A fresh 654 MB array costs its first-touch
            page faults (seconds on some VMs), more than the products; pass a buffer to reuse.
    """
    G, N = len(grid.theta), len(grid.phi)
    shape = (G, G, N, N, core.shape[2])
    if out is None:
        out = np.empty(shape, dtype)
    elif out.shape != shape:
        raise ValueError(f"out has shape {out.shape}, expected {shape}")
    for gv, s in slabs(M, core, grid, offset, dtype, post):
        out[:, gv] = s
    return out


def grid_mre(M, core, ref: np.ndarray, grid: Grid, offset=None, dtype=np.float32, post=None) -> Score:
    """MRE against ``ref`` on ``grid`` (:func:`slicejax.metrics.mre_np`), computed slab by
    slab without storing the reconstruction."""
    if ref.shape[:4] != (len(grid.theta),) * 2 + (len(grid.phi),) * 2:
        raise ValueError(f"reference shape {ref.shape} does not match grid {grid.shape}")
    return mre_np((ref[:, gv], s) for gv, s in slabs(M, core, grid, offset, dtype, post))


def evaluate_pairs(Mi: np.ndarray, Mv: np.ndarray, core: np.ndarray, offset=None,
                   chunk: int = 4096, post=None) -> np.ndarray:
    """Values at arbitrary direction pairs: sum_ab Mi[p, a] core[a, b, c] Mv[p, b] (+ offset).

    Args:
        Mi, Mv: (P, H) dense maps of the light and view directions.
        core: (H, H, C).
        offset: (C,) or None.
        post: applied in place to the result (an inverse value transform).
        chunk: pairs per block (bounds the (chunk, H, C) temporary).
    """
    H, _, C = core.shape
    P = Mi.shape[0]
    out = np.empty((P, C), np.result_type(Mi, core))
    flat = core.reshape(H, H * C)
    for s in range(0, P, chunk):
        left = (Mi[s:s + chunk] @ flat).reshape(-1, H, C)
        out[s:s + chunk] = np.einsum("pbc,pb->pc", left, Mv[s:s + chunk])
    if offset is not None:
        out += np.asarray(offset).reshape(1, C)
    if post is not None:
        post(out)
    return out
