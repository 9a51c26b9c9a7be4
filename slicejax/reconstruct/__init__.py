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

Modules (each imports only those above it; slice interpolation from :mod:`slicejax.interp1d`):

* :mod:`.lattice`: the slice lattice on the host (brackets, cells, corners, theta = 0);
* :mod:`.pointwise`: the formula term by term at arbitrary direction pairs
  (:func:`reconstruct_points`), the specification the kernels are tested against;
* :mod:`.tables`: what both grid kernels share (the slices interpolated at the grid's needs);
* :mod:`.gather`: the gather kernel, any grid;
* :mod:`.cells`: the cell kernel, where the grid's phi step divides a_s evenly;
* :mod:`.ongrid`: the geometry of a placement on a grid and the choice of kernel
  (:func:`reconstruct_grid`, :func:`grid_mre`).
"""

from slicejax.reconstruct.cells import CellReference
from slicejax.reconstruct.gather import GatherReference
from slicejax.reconstruct.ongrid import (
    PreparedReference,
    ReconGeometry,
    grid_mre,
    grid_mre_jit,
    mre_from_terms,
    prepare_reference,
    prepare_reference_jit,
    prepared_layout_key,
    recon_geometry,
    reconstruct_grid,
    reconstruct_grid_jit,
)
from slicejax.reconstruct.pointwise import PointGeometry, point_geometry, reconstruct_at, reconstruct_points
from slicejax.reconstruct.tables import SliceTables, slice_tables

__all__ = [
    "ReconGeometry",
    "recon_geometry",
    "slice_tables",
    "SliceTables",
    "reconstruct_points",
    "reconstruct_grid",
    "grid_mre",
    "mre_from_terms",
    "PreparedReference",
    "CellReference",
    "GatherReference",
    "prepare_reference",
    "prepare_reference_jit",
    "prepared_layout_key",
    "grid_mre_jit",
    "reconstruct_grid_jit",
    "PointGeometry",
    "point_geometry",
    "reconstruct_at",
]
