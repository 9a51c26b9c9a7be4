"""Posterior samples as a corner plot (the fit's emcee chains)."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from slicejax.plotting.style import MIN_FONT_PT

__all__ = ["corner_figure"]

CORNER_DPI = 150  # the figure's resolution; save with ``fig.savefig(path, dpi=fig.dpi)``


def corner_figure(samples: np.ndarray, names, truths=None, max_params: int | None = None, bins: int = 30,
                  dpi: int = CORNER_DPI):
    """Corner-style plot of posterior samples: histograms on the diagonal, 2D histograms
    of every pair below it (e.g. :func:`slicejax.fit.mcmc.sample_posterior` draws).

    Args:
        samples: (n, D) draws in physical units.
        names: the D parameter names (axis labels).
        truths: optional (D,) values drawn as lines (e.g. the least-squares optimum).
        max_params: plot at most this many parameters (the first ones); default: every
            parameter (the panels shrink so the figure stays at most about 14 in wide).
        bins: histogram bins per axis.
        dpi: the figure's resolution (at least 150 for print).

    Returns:
        A `matplotlib.figure.Figure`; save it with `fig.savefig(path, dpi=fig.dpi)`.
    """
    import corner

    samples = np.asarray(samples, np.float64)
    d = samples.shape[1] if max_params is None else min(samples.shape[1], int(max_params))
    samples, names = samples[:, :d], list(names)[:d]
    panel = min(1.9, 13.4 / max(d, 1))
    fig = Figure(figsize=(panel * d + 0.8, panel * d + 0.8), dpi=dpi)
    fig.subplots(d, d, squeeze=False)
    ranges = [np.percentile(samples[:, j], [0.5, 99.5]) for j in range(d)]
    ranges = [(a, b) if b > a else (a - 1e-12, b + 1e-12) for a, b in ranges]
    corner.corner(samples, fig=fig, labels=names, truths=None if truths is None else list(truths)[:d],
                  truth_color="tab:red", bins=bins, range=ranges, quantiles=[0.16, 0.5, 0.84],
                  max_n_ticks=3, label_kwargs={"fontsize": MIN_FONT_PT + 1}, plot_datapoints=False)
    for k, ax in enumerate(fig.axes):
        if k % d > k // d:  # corner leaves the upper triangle's panels blank: take them out
            ax.set_axis_off()
        ax.tick_params(labelsize=MIN_FONT_PT)
    fig.subplots_adjust(wspace=0.05, hspace=0.05, left=0.09, bottom=0.09, right=0.99, top=0.99)
    return fig
