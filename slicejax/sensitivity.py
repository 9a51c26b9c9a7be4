"""Which material properties make a material hard to acquire: the gradient of the
reconstruction's MRE with respect to an analytic model's parameters (issue 17;
docs/uncertainty.md, "Material sensitivity").

The sampler's discrete choices are held fixed (no gradient through the selection): the
measured mask of one acquisition, every index the reconstruction picks and the value
transform's offset. Differentiable: the model's values at the measured samples, the
reconstruction from them at a set of query points and the reference there (the model itself),
so ``d MRE / d theta`` is the total derivative of the subset MRE with the acquisition's
samples kept where they are. Pure JAX once built; :func:`figure` is the only plotting.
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

__all__ = ["mre_objective", "mre_gradient", "normalised", "library_sensitivities", "figure"]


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


def library_sensitivities(materials, placement, n_extra: int = 2000, grid=None, n_points: int = 20000,
                          seed: int = 0, interp: str = "pchip", transform_kind: str = "log"):
    """{material: {param: elasticity}} and {material: MRE %} for library materials: one
    simulated acquisition each (n0 + ``n_extra`` samples on ``placement``), the gradient on
    a seeded subset of ``grid`` (default the full grid). Host driver of :func:`mre_gradient`."""
    from slicejax import pipeline
    from slicejax.grid import FULL_GRID, subset_points
    from slicejax.io.sources import resolve
    from slicejax.transform import TransformSpec

    grid = grid or FULL_GRID
    st = pipeline.structure_for(placement)
    q = subset_points(grid, n_points, seed)
    spec = TransformSpec(transform_kind)
    sens, mres = {}, {}
    for name in materials:
        model = resolve(name).brdf
        state = pipeline.simulate(model, st.n0 + n_extra, placement, transform=spec)
        tf = pipeline.value_transform(spec, state)
        mre, g = mre_gradient(model, st, state.measured, q, interp, tf)
        sens[name], mres[name] = normalised(model, g, mre), mre
    return sens, mres


def figure(sens: dict, mres: dict | None = None):
    """A grouped bar chart of the elasticities, one group per parameter, one bar per
    material (a :class:`matplotlib.figure.Figure`)."""
    from matplotlib.figure import Figure

    names = list(sens)
    params = list(next(iter(sens.values())))
    fig = Figure(figsize=(max(6.0, 1.3 * len(params) + 0.25 * len(names)), 4.2), layout="constrained")
    ax = fig.add_subplot()
    w = 0.8 / max(len(names), 1)
    x = np.arange(len(params))
    import matplotlib

    colours = matplotlib.colormaps["tab20"]  # distinct colours for up to 20 materials
    for k, name in enumerate(names):
        label = name if mres is None else f"{name} ({mres[name]:.2f} %)"
        ax.bar(x + (k - (len(names) - 1) / 2) * w, [sens[name][p] for p in params], w, label=label,
               color=colours(k % 20))
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xticks(x, params)
    ax.set_ylabel("elasticity of the MRE, (theta / MRE) dMRE/dtheta")
    ax.set_title("Sensitivity of the reconstruction error to each material parameter")
    ax.legend(fontsize=6, ncol=2)
    return fig


def _main(argv=None) -> int:
    """``python -m slicejax.sensitivity --out FIG.png``: the figure over the library's Kurt materials."""
    import argparse
    import json

    from slicejax.io.materials import library
    from slicejax.slices import Placement

    p = argparse.ArgumentParser(prog="python -m slicejax.sensitivity", description=_main.__doc__)
    p.add_argument("--out", required=True, help="figure file (PNG, PDF, SVG)")
    p.add_argument("--model", default="kurt", help="model family of the library materials (default kurt)")
    p.add_argument("--e-s", type=float, default=16.0)
    p.add_argument("--a-s", type=float, default=36.0)
    p.add_argument("--n-extra", type=int, default=2000, help="samples beyond n0 (default 2000)")
    p.add_argument("--points", type=int, default=20000, help="grid subset size (default 20000)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    names = [n for n, s in library().items() if s.model == a.model]
    sens, mres = library_sensitivities(names, Placement(a.e_s, a.a_s), a.n_extra, n_points=a.points, seed=a.seed)
    figure(sens, mres).savefig(a.out, dpi=150)
    print(json.dumps({"figure": a.out, "mre_percent": mres, "elasticity": sens}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
