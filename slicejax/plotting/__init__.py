"""Figures of BRDFs, slices and acquisitions (matplotlib; every function returns a
:class:`matplotlib.figure.Figure` and touches no global pyplot state).

Two layers: :mod:`slicejax.plotting.data` computes what a figure shows from the core
(subspace images, slice curves, sample positions, allocation counts) as NumPy arrays;
the figure functions draw them.

* :func:`subspace_figure`: one subspace (theta_i, theta_v) over (phi_i, phi_v) with the
  axial/diagonal slices and measured samples (paper Figs. 2-3); reference,
  reconstruction, difference.
* :func:`mosaic_figure`: the 4D BRDF as a mosaic of subspaces, same three panels.
* :func:`slice_figure`: values along one slice: reference, samples, interpolant.
* :func:`allocation_figure`: where the adaptive samples went.
* :func:`render_figure`: rendered images side by side with a caption.
* :func:`mre_curves_figure`, :func:`placement_map_figure`: the placement study's Figs. 6
  and 17 (MRE against the budget; optimal placement per budget and its stability), and the
  comparison study's Fig. 8 (MRE against n per material and method).
* :func:`mre_bars_figure`: grouped MRE bars (the comparison study's Fig. 9).
* :func:`render_comparison_figure`: renderings on a grey backdrop, anti-aliased, above their
  per-pixel error maps on one colour scale per row (the comparison study's Fig. 10).
* :func:`corner_figure`: posterior samples of a fit (histograms and pairwise 2D histograms).

Style (:mod:`slicejax.plotting.style`): :data:`METHOD_COLOURS`, one colour per method in
every figure (the method under test, slices, in the strongest), :data:`MIN_FONT_PT`, log
axes with labelled minor ticks.

The studies' figures (:mod:`slicejax.study.figures`) are all drawn by these functions.
"""

from .data import SLICE_KINDS as SLICE_KINDS
from .data import Allocation as Allocation
from .data import SliceCurve as SliceCurve
from .data import SubspaceImages as SubspaceImages
from .data import SubspaceSamples as SubspaceSamples
from .data import allocation as allocation
from .data import evaluate_dirs as evaluate_dirs
from .data import grid_subspaces as grid_subspaces
from .data import reconstruct_dirs as reconstruct_dirs
from .data import slice_curve as slice_curve
from .data import subspace_images as subspace_images
from .data import subspace_samples as subspace_samples
from .posterior import corner_figure as corner_figure
from .renders import render_comparison_figure as render_comparison_figure
from .renders import render_figure as render_figure
from .renders import sphere_coverage as sphere_coverage
from .sensitivity import sensitivity_figure as sensitivity_figure
from .slices import allocation_figure as allocation_figure
from .slices import slice_figure as slice_figure
from .study import mre_bars_figure as mre_bars_figure
from .study import mre_curves_figure as mre_curves_figure
from .study import placement_label as placement_label
from .study import placement_map_figure as placement_map_figure
from .style import METHOD_COLOURS as METHOD_COLOURS
from .style import MIN_FONT_PT as MIN_FONT_PT
from .style import method_colour as method_colour
from .style import series_colours as series_colours
from .subspace import mosaic_figure as mosaic_figure
from .subspace import subspace_figure as subspace_figure

__all__ = [
    "METHOD_COLOURS",
    "MIN_FONT_PT",
    "SLICE_KINDS",
    "Allocation",
    "SliceCurve",
    "SubspaceImages",
    "SubspaceSamples",
    "allocation",
    "allocation_figure",
    "corner_figure",
    "evaluate_dirs",
    "grid_subspaces",
    "method_colour",
    "mosaic_figure",
    "mre_bars_figure",
    "mre_curves_figure",
    "sensitivity_figure",
    "placement_label",
    "placement_map_figure",
    "reconstruct_dirs",
    "render_comparison_figure",
    "render_figure",
    "series_colours",
    "slice_curve",
    "slice_figure",
    "sphere_coverage",
    "subspace_figure",
    "subspace_images",
    "subspace_samples",
]
