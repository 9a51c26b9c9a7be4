"""Which material properties make a material hard to acquire: the gradient of the
reconstruction's MRE with respect to an analytic model's parameters (docs/uncertainty.md,
"Material sensitivity").

The sampler's discrete choices are held fixed (no gradient through the selection): the
measured mask of one acquisition, every index the reconstruction picks and the value
transform's offset. Differentiable: the model's values at the measured samples, the
reconstruction from them at a set of query points and the reference there (the model itself),
so ``d MRE / d theta`` is the total derivative of the subset MRE with the acquisition's
samples kept where they are. Pure JAX; the library-wide figure is
``python -m slicejax.study sensitivity`` (:func:`slicejax.plotting.sensitivity_figure`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from slicejax.brdf import BRDF
from slicejax.defaults import DEFAULT_INTERP
from slicejax.metrics import mre_percent
from slicejax.reconstruct.pointwise import point_geometry, reconstruct_at
from slicejax.slices import SliceStructure
from slicejax.transform import ValueTransform

__all__ = ["mre_objective", "mre_gradient", "normalised"]


def mre_objective(structure: SliceStructure, measured, query_dirs, interp: str = DEFAULT_INTERP,
                  transform: ValueTransform | None = None):
    """``f(model) -> MRE %`` at ``query_dirs`` (Q, 4) degrees of the reconstruction from the
    model's values at the samples ``measured`` (U,) selects (held fixed), against the model
    at the query points. Pure JAX: differentiate with ``eqx.filter_grad``."""
    st = structure
    ids = np.flatnonzero(np.asarray(measured))
    sample_rad = jnp.asarray(np.deg2rad(st.dirs[ids]))
    q = np.asarray(query_dirs, np.float64).reshape(-1, 4)
    pg = point_geometry(st, q)
    q_rad = jnp.asarray(np.deg2rad(q))
    mask = jnp.asarray(np.asarray(measured))
    U = st.n_samples

    def f(model: BRDF):
        vals = jax.vmap(model)(sample_rad)
        values = jnp.zeros((U, 3), vals.dtype).at[ids].set(vals)
        rec = reconstruct_at(pg, mask, values, interp, transform)
        return mre_percent(jax.vmap(model)(q_rad), rec)

    return f


def mre_gradient(model: BRDF, structure: SliceStructure, measured, query_dirs, interp: str = DEFAULT_INTERP,
                 transform: ValueTransform | None = None):
    """(MRE %, d MRE / d field as a model of the same shape) at the model (see
    :func:`mre_objective`)."""
    f = mre_objective(structure, measured, query_dirs, interp, transform)
    mre, g = eqx.filter_jit(eqx.filter_value_and_grad(f))(model)
    return float(mre), g


def normalised(model: BRDF, grad: BRDF, mre: float) -> dict[str, float]:
    """Elasticity of the MRE per schema parameter: ``sum(theta * d MRE / d theta) / MRE``
    over its channels and lobes (the relative change of the MRE when that parameter is
    scaled by 1 + eps, per eps). The orientation ``gamma`` is left out (an angle has no scale)."""
    out = {}
    for name in type(model).SCHEMA.params:
        x = np.asarray(getattr(model, name), np.float64)
        d = np.asarray(getattr(grad, name), np.float64)
        out[name] = float(np.sum(x * d) / mre) if mre > 0 else float("nan")
    return out
