"""A differentiable placement objective (issue 17, first part): the MRE at a set of query
points as a function of a placement's interior elevations, with the sampler's discrete
choices held fixed.

Held fixed (the selection, no gradient): which samples are measured (a sampler state's
``measured`` mask, sample ids being lattice positions that survive a move of the
elevations), every index the reconstruction picks (the elevation bracket of each query
theta, the slice cells, the grid intervals along slices) and the transform's offset.
Differentiable: the positions of the samples (theta of the grid position ``j`` of interval
``k`` is ``E_k + (E_{k+1} - E_k) j / 2**L``), their values from the model at the moved
positions, the horizontal slices' knots and the elevation weights ``z = (theta - E_a) /
(E_{a+1} - E_a)`` of the 4D formula. The objective is then piecewise smooth in the interior
elevations, and its gradient is exact wherever a small move changes no selection (tested
against central finite differences in tests/test_placements.py).

Pure JAX once built: :func:`elevation_objective` precomputes the fixed part on the host
and returns ``f(interior) -> MRE %``, to be jitted and differentiated (``jax.grad(f)``).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from slicejax.brdf import BRDF
from slicejax.defaults import DEFAULT_INTERP
from slicejax.reconstruct.lattice import brackets
from slicejax.reconstruct.pointwise import _reconstruct_at, point_geometry
from slicejax.slices import SliceStructure
from slicejax.transform import ValueTransform

__all__ = ["elevation_objective", "sample_theta_indices", "theta_positions", "subset_mre"]


def sample_theta_indices(structure: SliceStructure) -> tuple[np.ndarray, np.ndarray]:
    """(theta_i, theta_v) indices into ``h_t`` of every sample (U,), decoded from its key."""
    n_phi, M_h = structure.az_t.shape[0], structure.h_t.shape[0]
    r = structure.keys // n_phi
    tv = r % M_h
    ti = (r // M_h) // n_phi
    return ti.astype(np.int32), tv.astype(np.int32)


def theta_positions(elev: jnp.ndarray, h_level: int, M_h: int) -> jnp.ndarray:
    """The horizontal grid ``h_t`` (M_h,) of elevations ``elev``, as build_structure forms it:
    each elevation interval split into h_level equal steps, then the last elevation."""
    idx = np.arange(M_h - 1)
    k, j = idx // h_level, idx % h_level
    inner = elev[k] + (elev[k + 1] - elev[k]) * j / h_level
    return jnp.concatenate([inner, elev[-1:]])


def subset_mre(ref, rec):
    """MRE % over the channels with ref > 0: sum of |ref - rec| / ref over their count."""
    ok = ref > 0
    rel = jnp.where(ok, jnp.abs(ref - rec) / jnp.where(ok, ref, 1.0), 0.0)
    return 100.0 * rel.sum() / jnp.maximum(ok.sum(), 1).astype(rel.dtype)


def elevation_objective(structure: SliceStructure, measured, brdf: BRDF, query_dirs,
                        interp: str = DEFAULT_INTERP, transform: ValueTransform | None = None,
                        ref=None):
    """The MRE at query direction pairs as a function of the interior elevations.

    Args:
        structure: the placement's slice structure (its elevations are the starting point).
        measured: (U,) the sampler's selection, held fixed.
        brdf: the material (a JAX model: values at moved sample positions are differentiable).
        query_dirs: (Q, 4) direction pairs in degrees where the MRE is taken (e.g. a seeded
            grid subset, :func:`slicejax.study.placement.subset_points`, or the whole grid).
        interp: "linear" or "pchip".
        transform: interpolate in this value domain (its offset held fixed).
        ref: (Q, 3) reference values (default: the model at the query points).

    Returns:
        ``(f, x0)``: ``f(interior) -> MRE %``, pure JAX; ``x0`` the structure's interior
        elevations, where ``f`` equals the pointwise reconstruction's MRE.
    """
    st = structure
    elev0 = np.asarray(st.elev, np.float64)
    if len(elev0) < 3:
        raise ValueError("the placement has no interior elevation to move")
    q = np.asarray(query_dirs, np.float64).reshape(-1, 4)
    pg = point_geometry(st, q)
    a, _ = brackets(q[:, 0], elev0)  # held: the bracket of each query theta
    b, _ = brackets(q[:, 2], elev0)
    th_i = np.clip(q[:, 0], elev0[0], elev0[-1])
    th_v = np.clip(q[:, 2], elev0[0], elev0[-1])
    ti, tv = sample_theta_indices(st)
    ids = np.flatnonzero(np.asarray(measured))
    phi = st.dirs[ids][:, [1, 3]]
    ti_m, tv_m = ti[ids], tv[ids]
    M_h, h_level, U = st.h_t.shape[0], st.h_level, st.n_samples
    if ref is None:
        ref = jax.vmap(brdf)(jnp.deg2rad(jnp.asarray(q)))
    ref = jnp.asarray(ref)
    measured = jnp.asarray(measured)
    lo, hi = elev0[:1], elev0[-1:]

    def f(interior):
        elev = jnp.concatenate([jnp.asarray(lo, interior.dtype), interior, jnp.asarray(hi, interior.dtype)])
        h_t = theta_positions(elev, h_level, M_h)
        d = jnp.stack([h_t[ti_m], phi[:, 0], h_t[tv_m], phi[:, 1]], 1)
        vals = jax.vmap(brdf)(jnp.deg2rad(d))
        values = jnp.zeros((U, 3), vals.dtype).at[ids].set(vals)
        z = (th_i - elev[a]) / (elev[a + 1] - elev[a])
        w = (th_v - elev[b]) / (elev[b + 1] - elev[b])
        w_sub = jnp.stack([(1 - z) * (1 - w), (1 - z) * w, z * (1 - w), z * w])
        g = eqx.tree_at(lambda p: (p.w_sub, p.w_z, p.w_w), pg, (w_sub, jnp.stack([1 - z, z]), jnp.stack([1 - w, w])))
        if g.hv:
            g = eqx.tree_at(lambda p: p.h_t, g, h_t)
        if transform is None:
            rec = _reconstruct_at(g, measured, values, interp)
        else:
            rec = transform.inverse(_reconstruct_at(g, measured, transform.forward(values), interp))
        return subset_mre(ref, rec)

    return f, jnp.asarray(elev0[1:-1])
