"""Posterior samples as a corner plot (the fit's emcee chains)."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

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
    samples = np.asarray(samples, np.float64)
    d = samples.shape[1] if max_params is None else min(samples.shape[1], int(max_params))
    names = list(names)[:d]
    panel = min(1.9, 13.4 / max(d, 1))
    fig = Figure(figsize=(panel * d + 0.8, panel * d + 0.8), dpi=dpi)
    axes = fig.subplots(d, d, squeeze=False)
    ranges = [np.percentile(samples[:, j], [0.5, 99.5]) for j in range(d)]
    ranges = [(a, b) if b > a else (a - 1e-12, b + 1e-12) for a, b in ranges]
    for i in range(d):
        for j in range(d):
            ax = axes[i, j]
            if j > i:
                ax.set_axis_off()
                continue
            if i == j:
                ax.hist(samples[:, j], bins=bins, range=ranges[j], histtype="step", color="k")
                q = np.percentile(samples[:, j], [16, 50, 84])
                for v, ls in zip(q, (":", "-", ":")):
                    ax.axvline(v, color="tab:blue", ls=ls, lw=0.8)
                ax.set_yticks([])
            else:
                ax.hist2d(samples[:, j], samples[:, i], bins=bins, range=[ranges[j], ranges[i]], cmap="Greys")
                if truths is not None:
                    ax.axhline(truths[i], color="tab:red", lw=0.6)
                ax.yaxis.set_major_locator(MaxNLocator(3))
            if truths is not None:
                ax.axvline(truths[j], color="tab:red", lw=0.6)
            ax.xaxis.set_major_locator(MaxNLocator(3))
            if i == d - 1:
                ax.set_xlabel(names[j], fontsize=MIN_FONT_PT + 1)
                ax.tick_params(axis="x", labelrotation=45)
            else:
                ax.set_xticklabels([])
            if j == 0 and i > 0:
                ax.set_ylabel(names[i], fontsize=MIN_FONT_PT + 1)
            elif j > 0:
                ax.set_yticklabels([])
            ax.tick_params(labelsize=MIN_FONT_PT)
    fig.subplots_adjust(wspace=0.05, hspace=0.05, left=0.09, bottom=0.09, right=0.99, top=0.99)
    return fig
