"""Posterior samples as a corner plot (the fit's emcee chains)."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

__all__ = ["corner_figure"]


def corner_figure(samples: np.ndarray, names, truths=None, max_params: int = 8, bins: int = 30):
    """Corner-style plot of posterior samples: histograms on the diagonal, 2D histograms
    of every pair below it (e.g. :func:`slicejax.fit.mcmc.sample_posterior` draws).

    Args:
        samples: (n, D) draws in physical units.
        names: the D parameter names (axis labels).
        truths: optional (D,) values drawn as lines (e.g. the least-squares optimum).
        max_params: plot at most this many parameters (the first ones); a D = 30 corner
            is unreadable.
        bins: histogram bins per axis.

    Returns:
        A `matplotlib.figure.Figure`; save it with `fig.savefig(path)`.
    """
    samples = np.asarray(samples, np.float64)
    d = min(samples.shape[1], int(max_params))
    names = list(names)[:d]
    fig = Figure(figsize=(1.9 * d + 0.6, 1.9 * d + 0.6))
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
            if truths is not None:
                ax.axvline(truths[j], color="tab:red", lw=0.6)
            if i == d - 1:
                ax.set_xlabel(names[j], fontsize=7)
            else:
                ax.set_xticklabels([])
            if j == 0 and i > 0:
                ax.set_ylabel(names[i], fontsize=7)
            elif j > 0:
                ax.set_yticklabels([])
            ax.tick_params(labelsize=6)
    fig.subplots_adjust(wspace=0.05, hspace=0.05)
    return fig
