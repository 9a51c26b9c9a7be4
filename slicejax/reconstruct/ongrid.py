"""Reconstruction on the regular evaluation grid: the geometry of a placement on a grid
(:func:`recon_geometry`), the dense grid (:func:`reconstruct_grid`) and the MRE terms against a
reference (:func:`grid_mre`), each run by the cell kernel (:mod:`.cells`) where its layout
applies and by the gather kernel (:mod:`.gather`) elsewhere.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from slicejax._jit import backend_jit, device_array
from slicejax.defaults import DEFAULT_INTERP
from slicejax.grid import Grid
from slicejax.reconstruct import cells, gather
from slicejax.reconstruct.cells import CellGeometry, CellReference
from slicejax.reconstruct.gather import GatherGeometry, GatherReference
from slicejax.reconstruct.tables import SliceGeometry, phi_plane, slice_geometry, slice_tables
from slicejax.slices import SliceStructure
from slicejax.transform import ValueTransform

__all__ = [
    "ReconGeometry",
    "recon_geometry",
    "PreparedReference",
    "prepare_reference",
    "prepare_reference_jit",
    "prepared_layout_key",
    "reconstruct_grid",
    "reconstruct_grid_jit",
    "grid_mre",
    "grid_mre_jit",
    "mre_from_terms",
]


# the untransformed method: ValueTransform's "none" returns its input as it is
_IDENTITY = ValueTransform(np.zeros(3, np.float32), "none")

# what prepare_reference gives: the cell layout's reordered 1 / ref, or the reference itself
PreparedReference = CellReference | GatherReference


class ReconGeometry(eqx.Module):
    """Static arrays of one placement on one grid (build with :func:`recon_geometry`): the
    slices both kernels read, the gather kernel's per-point lookups, and the cell layout
    where it applies (None elsewhere)."""

    slices: SliceGeometry
    gather: GatherGeometry
    cells: CellGeometry | None

    @property
    def fast(self) -> bool:
        """Whether the cell kernel applies (see :func:`recon_geometry`)."""
        return self.cells is not None


def recon_geometry(structure: SliceStructure, grid: Grid) -> ReconGeometry:
    """Precompute the static index arrays of a placement on a grid (host, NumPy).

    The fast cell kernel of :func:`grid_mre`/:func:`reconstruct_grid` applies when
    ``a_s / phi_step`` is an even integer (true for every placement of the paper's Table 1 on
    the 2-degree evaluation grid); other combinations use the gather kernel. The grid's
    theta_max may differ from the placement's: a grid theta above the placement's theta_max
    takes the value at theta_max, as in the pointwise formula (:mod:`.pointwise`).
    """
    p = structure.placement
    sg = slice_geometry(structure, grid)
    plane = phi_plane(structure, grid)
    cg = cells.cell_geometry(plane, p.a_s / grid.phi_step, grid.theta, np.asarray(sg.th_a))
    return ReconGeometry(sg, gather.gather_geometry(plane, grid.theta), cg)


def prepare_reference(rg: ReconGeometry, ref) -> PreparedReference:
    """Reorder a reference [theta_i, theta_v, phi_i, phi_v, channel] once for
    :func:`grid_mre` against this geometry (the layout depends on the placement's a_s and
    the grid). Costs about one pass of a gather over the reference; a reference already
    prepared is returned as it is."""
    if isinstance(ref, PreparedReference):
        return ref
    return prepare_reference_jit(rg, device_array(ref))  # a NumPy map is aliased, not copied


def _prepare_reference(rg: ReconGeometry, ref) -> PreparedReference:
    G, N = rg.slices.theta.shape[0], rg.slices.n_phi
    ref = ref.reshape(G, G, N, N, 3)
    ok = ref > 0
    n_ok = ok.sum(axis=(2, 3, 4), dtype=jnp.int32)
    n_out = N * N * 3 - n_ok
    if not rg.fast:
        return GatherReference(ref.reshape(G, G, N * N, 3), n_ok, n_out)
    return cells.cell_reference(rg.cells, ref, ok, n_ok, n_out)


prepare_reference_jit = jax.jit(_prepare_reference)


def prepared_layout_key(rg: ReconGeometry) -> str | None:
    """A short key of the layout :func:`prepare_reference` gives on this geometry
    (:func:`.cells.layout_key`), or None when there is no cell layout (the prepared
    reference is then the reference itself)."""
    if not rg.fast:
        return None
    return cells.layout_key(rg.slices, rg.cells)


def reconstruct_grid(
    rg: ReconGeometry, measured, values, interp: str = DEFAULT_INTERP, transform: ValueTransform | None = None
) -> Float[Array, "G G N N 3"]:
    """The dense BRDF on the grid, [theta_i, theta_v, phi_i, phi_v, channel]; with a
    ``transform``, interpolated in its domain and mapped back."""
    tf = transform or _IDENTITY
    tabs = slice_tables(rg.slices, measured, tf.forward(values), interp)
    if not rg.fast:
        return gather.reconstruct(rg.slices, rg.gather, tabs, tf)
    return cells.reconstruct(rg.slices, rg.cells, tabs, tf)


def grid_mre(rg: ReconGeometry, measured, values, ref, interp: str = DEFAULT_INTERP,
             transform: ValueTransform | None = None):
    """MRE terms of the reconstruction against a reference on the grid.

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
    tabs = slice_tables(rg.slices, measured, tf.forward(values), interp)
    if isinstance(ref, GatherReference):
        s = gather.relative_errors(rg.slices, rg.gather, tabs, ref, tf)
    else:
        s = cells.relative_errors(rg.slices, rg.cells, tabs, ref, tf)
    return s, ref.n_ok, ref.n_out


def mre_from_terms(terms) -> tuple[float, int]:
    """(MRE in percent, points left out) from :func:`grid_mre`'s per-slab terms."""
    s, n, e = (np.asarray(t, np.float64) for t in terms)
    return 100.0 * float(s.sum()) / max(float(n.sum()), 1.0), int(e.sum())


reconstruct_grid_jit = backend_jit(reconstruct_grid, static_argnames=("interp",), persist=True)
grid_mre_jit = backend_jit(grid_mre, static_argnames=("interp",), persist=True)
