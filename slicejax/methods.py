"""The registry of reconstruction methods: ``build_method(name, brdf, n, **options)`` builds
a registered :class:`slicejax.method.Reconstruction` from a simulated acquisition of ``n``
samples of ``brdf`` (:data:`METHODS`: slices, ref2, barycentric, rbf, brdf; extended by
:func:`register_method`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from slicejax.defaults import DEFAULT_INTERP, DEFAULT_TRANSFORM, DEFAULT_TRANSFORM_REL
from slicejax.method import BRDFReconstruction, Reconstruction, Slices

__all__ = ["Reconstruction", "Slices", "BRDFReconstruction", "METHODS", "register_method", "build_method",
           "SLICE_METHODS"]


Builder = Callable[..., Reconstruction]
METHODS: dict[str, Builder] = {}
"""name -> builder(brdf, n, **options): the method fitted to a simulated acquisition of n samples."""
SLICE_METHODS = ("slices", "ref2")
"""The registered methods that acquire on slices (their options: placement, algorithm, interp, transform)."""


def register_method(name: str, builder: Builder | None = None):
    """Register ``builder`` under ``name`` (usable as a decorator)."""
    def put(b: Builder) -> Builder:
        METHODS[name] = b
        return b

    return put if builder is None else put(builder)


def build_method(name: str, brdf, n: int | None = None, **options) -> Reconstruction:
    """The method ``name`` built from a simulated acquisition of ``n`` samples of ``brdf``.

    Raises:
        KeyError: no such method.
        slicejax.sampling.BudgetError: n is below what the method needs (slices: n0).
        ValueError: options the method refuses (an RBF shape too small to factor).
    """
    if name not in METHODS:
        raise KeyError(f"method {name!r} is not one of {', '.join(METHODS)}")
    return METHODS[name](brdf, n, **options)


def _slices_builder(hv: bool) -> Builder:
    def build(brdf, n, *, placement=None, placement_table=None, algorithm=None, interp: str = DEFAULT_INTERP,
              transform: str = DEFAULT_TRANSFORM, rel: float | None = None) -> Slices:
        """Adaptive acquisition (Algorithm 1) on ``placement``, by default the study table's
        for n (:func:`slicejax.io.tables.placement_for`), decisions in the value domain of
        ``transform`` with offset ``rel`` (defaults: the method `slicejax simulate` runs)."""
        from slicejax import pipeline
        from slicejax.sampling import BudgetError
        from slicejax.slices import Placement
        from slicejax.transform import TransformSpec

        if placement is None:
            from slicejax.io.tables import placement_for

            e_s, a_s, _ = placement_for(n, placement_table)
            placement = Placement(e_s=e_s, a_s=a_s, theta_max=80.0, min_step=0.5, hv=hv)
        n0 = pipeline.structure_for(placement).n0
        if n < n0:
            raise BudgetError(f"n = {n} is smaller than n0 = {n0}, the number of slice intersections")
        spec = TransformSpec(transform, rel if rel is not None else DEFAULT_TRANSFORM_REL)
        state = pipeline.simulate(brdf, n, placement, pipeline.AlgorithmParams(**(algorithm or {})), spec)
        return Slices(placement, state.measured, state.values, pipeline.value_transform(spec, state), interp,
                      bool(state.exhausted))

    return build


register_method("slices", _slices_builder(hv=True))
register_method("ref2", _slices_builder(hv=False))  # Ref. [2]: no horizontal / vertical slices


def _scheme_samples(brdf, n, scheme):
    from slicejax.baselines import schemes
    from slicejax.brdf import evaluate

    sc = schemes.scheme(scheme if scheme is not None else schemes.nearest_scheme(n))
    return sc, evaluate(brdf, sc.pairs()).astype(np.float64)


@register_method("barycentric")
def _barycentric(brdf, n=None, *, scheme: int | None = None):
    """Uniform scheme ``scheme`` (default: the one nearest n samples), barycentric interpolation."""
    from slicejax.baselines import barycentric

    return barycentric.fit(*_scheme_samples(brdf, n, scheme))


@register_method("rbf")
def _rbf(brdf, n=None, *, scheme: int | None = None, **options):
    """Uniform scheme ``scheme`` (default: the one nearest n samples), RBF interpolation
    (``options``: those of :func:`slicejax.baselines.rbf.fit`)."""
    from slicejax.baselines import rbf

    return rbf.fit(*_scheme_samples(brdf, n, scheme), **options)


@register_method("brdf")
def _brdf(brdf, n=None) -> BRDFReconstruction:
    """The BRDF itself (a fitted model or a dense table built elsewhere)."""
    return BRDFReconstruction(brdf)

