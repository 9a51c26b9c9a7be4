"""The sensitivity of the MRE to each material parameter, as a grouped bar chart."""

from __future__ import annotations

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from slicejax.plotting.style import MIN_FONT_PT

__all__ = ["sensitivity_figure"]


def sensitivity_figure(sens: dict, mres: dict | None = None) -> Figure:
    """A grouped bar chart of the elasticities, one group per parameter, one bar per
    material (a :class:`matplotlib.figure.Figure`)."""
    names = list(sens)
    params = list(next(iter(sens.values())))
    fig = Figure(figsize=(max(6.0, 1.3 * len(params) + 0.25 * len(names)), 4.2), layout="constrained")
    ax = fig.add_subplot()
    w = 0.8 / max(len(names), 1)
    x = np.arange(len(params))
    colours = matplotlib.colormaps["tab20"]  # distinct colours for up to 20 materials
    for k, name in enumerate(names):
        label = name if mres is None else f"{name} ({mres[name]:.2f} %)"
        ax.bar(x + (k - (len(names) - 1) / 2) * w, [sens[name][p] for p in params], w, label=label,
               color=colours(k % 20))
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xticks(x, params)
    ax.set_ylabel("elasticity of the MRE, (theta / MRE) dMRE/dtheta")
    ax.set_title("Sensitivity of the reconstruction error to each material parameter")
    ax.legend(fontsize=MIN_FONT_PT, ncol=2)
    return fig
