"""What a reconstruction method is: one contract for every way of reconstructing a BRDF from
measurements (the registry that builds them by name: :mod:`slicejax.methods`).

A :class:`Reconstruction` is an `equinox.Module` with

* ``rec(dirs)``: values (N, 3) in 1/sr at direction pairs (N, 4) [theta_i, phi_i, theta_v,
  phi_v] in DEGREES (the convention of :func:`slicejax.brdf.evaluate`);
* ``rec.on_grid(grid)``: the dense reconstruction [theta_i, theta_v, phi_i, phi_v, 3];
* ``rec.score(reference, grid)``: its :class:`slicejax.metrics.Score` against a reference
  on the grid (MRE and log-RMSE; ``mre_only=True`` skips the log-RMSE and, where the method
  can, never holds the dense reconstruction).

Implementations: :class:`Slices` (adaptive slices, delegating to :mod:`slicejax.pipeline`),
:class:`BRDFReconstruction` (any :class:`slicejax.brdf.BRDF`: a fitted model, a dense
table), and the uniform-scheme baselines :class:`slicejax.baselines.barycentric.Barycentric`
and :class:`slicejax.baselines.rbf.RBF`.
"""

from __future__ import annotations

import abc

import equinox as eqx
import numpy as np

from slicejax import metrics
from slicejax.defaults import DEFAULT_INTERP
from slicejax.grid import Grid

__all__ = ["Reconstruction", "Slices", "BRDFReconstruction"]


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
        from slicejax.reconstruct.pointwise import point_geometry, reconstruct_at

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
