"""One contract for every way of reconstructing a BRDF from measurements, and a registry
that builds them by name.

A :class:`Reconstruction` is an `equinox.Module` with

* ``rec(dirs)``: values (N, 3) in 1/sr at direction pairs (N, 4) [theta_i, phi_i, theta_v,
  phi_v] in DEGREES (the convention of :func:`slicejax.brdf.evaluate`);
* ``rec.on_grid(grid)``: the dense reconstruction [theta_i, theta_v, phi_i, phi_v, 3];
* ``rec.score(reference, grid)``: its :class:`slicejax.metrics.Score` against a reference
  on the grid (MRE and log-RMSE; ``mre_only=True`` skips the log-RMSE and, where the method
  can, never holds the dense reconstruction).

Implementations: :class:`Slices` (adaptive slices, delegating to :mod:`slicejax.pipeline`),
:class:`slicejax.baselines.barycentric.Barycentric` and :class:`slicejax.baselines.rbf.RBF`
(uniform schemes), :class:`BRDFReconstruction` (any :class:`slicejax.brdf.BRDF`: a fitted
model, a dense table).

``build_method(name, brdf, n, **options)`` builds a registered method from a simulated
acquisition of ``n`` samples of ``brdf`` (:data:`METHODS`, extended by
:func:`register_method`).
"""

from __future__ import annotations

import abc
from collections.abc import Callable

import equinox as eqx
import numpy as np

from slicejax import metrics
from slicejax.defaults import DEFAULT_INTERP, DEFAULT_TRANSFORM_REL
from slicejax.grid import Grid

__all__ = ["Reconstruction", "Slices", "BRDFReconstruction", "METHODS", "register_method", "build_method",
           "SLICE_METHODS"]


class Reconstruction(eqx.Module):
    """A reconstructed BRDF: values at direction pairs in degrees, on a grid, and its score."""

    @abc.abstractmethod
    def __call__(self, dirs) -> np.ndarray:
        """Values (N, 3) at direction pairs (N, 4) [theta_i, phi_i, theta_v, phi_v], degrees."""

    def on_grid(self, grid: Grid) -> np.ndarray:
        """The reconstruction on the grid, float32 [theta_i, theta_v, phi_i, phi_v, 3], one
        theta_i slab of direction pairs at a time."""
        out = np.empty(grid.shape, np.float32)
        for gi in range(len(grid.theta)):
            out[gi] = self(grid.dirs_block(gi)).reshape(grid.shape[1:])
        return out

    def score(self, reference: np.ndarray, grid: Grid, *, mre_only: bool = False) -> metrics.Score:
        """MRE and log-RMSE against ``reference`` on ``grid`` (:func:`slicejax.metrics.grid_score`)."""
        return metrics.grid_score(reference, self.on_grid(grid), grid.theta, mre_only)


class Slices(Reconstruction):
    """Adaptive slices: a sampler's measurements on a placement's slices, reconstructed by
    interpolation along the slices (paper Sec. 5).

    Attributes:
        placement: the slices' placement.
        measured, values: the sampler state's mask (U,) and values (U, 3).
        transform: the value domain of the interpolation (None: the values themselves).
        interp: "linear" or "pchip".
        exhausted: whether the acquisition measured every sample of the placement.
    """

    placement: object = eqx.field(static=True)
    measured: object
    values: object
    transform: object = None
    interp: str = eqx.field(static=True, default=DEFAULT_INTERP)
    exhausted: bool = eqx.field(static=True, default=False)

    @property
    def n0(self) -> int:
        from slicejax import pipeline

        return pipeline.structure_for(self.placement).n0

    def __call__(self, dirs) -> np.ndarray:
        from slicejax import pipeline
        from slicejax.pointwise import point_geometry, reconstruct_at

        pg = point_geometry(pipeline.structure_for(self.placement), dirs)
        return np.asarray(reconstruct_at(pg, self.measured, self.values, self.interp, self.transform))

    def on_grid(self, grid: Grid) -> np.ndarray:
        from slicejax import pipeline

        return pipeline.reconstruct_grid(self.placement, self.measured, self.values, grid, self.interp,
                                         self.transform)

    def score(self, reference, grid: Grid, *, mre_only: bool = False) -> metrics.Score:
        """The MRE of the fused reconstruct-and-score kernel (:func:`slicejax.pipeline.grid_mre`;
        ``reference`` may be prepared by :func:`slicejax.pipeline.prepare_reference`), then
        the log-RMSE of the dense reconstruction."""
        from slicejax import pipeline

        mre, left = pipeline.grid_mre(self.placement, self.measured, self.values, reference, grid, self.interp,
                                      self.transform)
        s = metrics.Score(mre, float("nan"), grid.size - left, left)
        return s if mre_only else s._replace(log_rmse=metrics.log_rmse(reference, self.on_grid(grid), grid.theta))


class BRDFReconstruction(Reconstruction):
    """Any BRDF (a fitted model, a dense table, an analytic material) as a reconstruction."""

    brdf: object

    def __call__(self, dirs) -> np.ndarray:
        from slicejax.brdf import evaluate

        return evaluate(self.brdf, dirs)


# --------------------------------------------------------------------------- registry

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
              transform: str = "none", rel: float | None = None) -> Slices:
        """Adaptive acquisition (Algorithm 1) on ``placement``, by default the study table's
        for n (:func:`slicejax.io.tables.placement_for`), decisions in the value domain of
        ``transform`` with offset ``rel``."""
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

