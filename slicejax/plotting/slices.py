"""Values along one slice (reference curve, adaptive samples, interpolant) and where the
adaptive samples went (counts per slice type, batch, subspace and elevation)."""

from __future__ import annotations

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from slicejax.plotting._common import CHANNEL_COLOURS, CHANNEL_NAMES, SLICE_COLOURS, new_figure
from slicejax.plotting.data import Allocation, SliceCurve

__all__ = ["slice_figure", "allocation_figure"]

_TEX = {"phi_v": r"$\phi_v$", "theta_v": r"$\theta_v$", "theta_i": r"$\theta_i$"}


def slice_figure(curve: SliceCurve, *, channels=(0, 1, 2), log: bool = False, ax=None,
                 title: str | None = None) -> Figure:
    """A slice's reference curve (solid), its interpolant (dashed) and its measured samples
    (squares: slice intersections, circles: adaptive samples), per channel.

    Args:
        curve: from :func:`slicejax.plotting.slice_curve`.
        channels: which RGB channels to draw.
        log: logarithmic value axis.
        ax: draw into this Axes (of an existing figure) instead of a new figure.
        title: default: the slice's label.

    Returns:
        The figure holding the plot.
    """
    if ax is None:
        fig = new_figure(8.0, 3.6)
        ax = fig.subplots()
    else:
        fig = ax.figure
    init = curve.sample_step == 0
    for c in channels:
        col = CHANNEL_COLOURS[c]
        name = CHANNEL_NAMES[c]
        if curve.reference is not None:
            ax.plot(curve.t, curve.reference[:, c], color=col, lw=1.2, label=f"{name} reference")
        ax.plot(curve.t, curve.interpolant[:, c], color=col, lw=1.0, ls="--", label=f"{name} interpolant")
        ax.scatter(curve.sample_t[~init], curve.sample_values[~init, c], s=14, facecolors="none",
                   edgecolors=col, linewidths=0.8, zorder=3)
        ax.scatter(curve.sample_t[init], curve.sample_values[init, c], s=22, marker="s", color=col,
                   edgecolors="black", linewidths=0.5, zorder=4)
    # one legend entry per marker kind, in black, after the per-channel lines
    ax.scatter([], [], s=14, facecolors="none", edgecolors="black", label="adaptive samples")
    ax.scatter([], [], s=22, marker="s", color="grey", edgecolors="black", label="intersections")
    if log:
        ax.set_yscale("log")
    hi = curve.t[-1]
    ax.set_xlim(curve.t[0], hi)
    if curve.parameter == "phi_v":
        ax.set_xticks(np.arange(0, 361, 45))
    ax.set_xlabel(_TEX.get(curve.parameter, curve.parameter) + ", deg")
    ax.set_ylabel("BRDF, 1/sr")
    ax.set_title(title or curve.label, fontsize=9, color=SLICE_COLOURS.get(curve.kind, "black"))
    ax.legend(fontsize=8, ncol=2, loc="best", framealpha=0.8)
    ax.grid(alpha=0.3)
    return fig


def allocation_figure(alloc: Allocation, *, title: str | None = None, width: float = 14.0) -> Figure:
    """Where the adaptive samples went: per slice type and batch (stacked bars), per
    subspace (theta_i x theta_v heat map) and along the horizontal slices (theta_i
    elevation x theta_v position).

    Args:
        alloc: from :func:`slicejax.plotting.allocation`.
        title: default gives the sample counts.
        width: figure width in inches.
    """
    fig = new_figure(width, width * 0.32)
    ax_t, ax_s, ax_h = fig.subplots(1, 3, width_ratios=[1.0, 1.0, 1.4])

    names = list(alloc.by_type)
    bottom = np.zeros(len(names))
    cmap = matplotlib.colormaps["viridis"]
    B = len(alloc.steps)
    for bi, step in enumerate(alloc.steps):
        h = np.array([alloc.by_type[n][bi] for n in names], float)
        ax_t.bar(names, h, bottom=bottom, color=cmap(bi / max(B - 1, 1)), edgecolor="white", lw=0.3,
                 label=f"batch {step}" if B <= 12 else None)
        bottom += h
    for x, tot in enumerate(bottom):
        ax_t.text(x, tot, f"{int(tot)}", ha="center", va="bottom", fontsize=8)
    ax_t.set_ylabel("adaptive samples on slices of the type")
    ax_t.set_title("per slice type and batch", fontsize=9)
    if B <= 12:
        ax_t.legend(fontsize=8, ncol=2)

    E = len(alloc.elev)
    im = ax_s.imshow(alloc.per_subspace, cmap="viridis", origin="upper")
    for a in range(E if E <= 10 else 0):  # more elevations: cells too small for 8 pt counts
        for b in range(E):
            v = alloc.per_subspace[a, b]
            ax_s.text(b, a, str(v), ha="center", va="center", fontsize=8,
                      color="white" if v < 0.6 * max(alloc.per_subspace.max(), 1) else "black")
    ax_s.set_xticks(range(E), [f"{e:g}" for e in alloc.elev], fontsize=8)
    ax_s.set_yticks(range(E), [f"{e:g}" for e in alloc.elev], fontsize=8)
    ax_s.set_xlabel(r"$\theta_v$, deg")
    ax_s.set_ylabel(r"$\theta_i$, deg")
    ax_s.set_title("axial + diagonal, per subspace", fontsize=9)
    fig.colorbar(im, ax=ax_s, shrink=0.8)

    if alloc.per_horizontal.sum() or alloc.by_type["horizontal"].sum():
        im = ax_h.imshow(alloc.per_horizontal, aspect="auto", cmap="viridis", origin="upper",
                         extent=(alloc.h_edges[0], alloc.h_edges[-1], E - 0.5, -0.5), interpolation="nearest")
        ax_h.set_yticks(range(E), [f"{e:g}" for e in alloc.elev], fontsize=8)
        for e in alloc.elev:
            ax_h.axvline(e, color="white", lw=0.4, alpha=0.6)
        fig.colorbar(im, ax=ax_h, shrink=0.8)
    else:
        ax_h.text(0.5, 0.5, "no horizontal slices", ha="center", va="center", transform=ax_h.transAxes)
    ax_h.set_xlabel(r"$\theta_v$ along the slice, deg (bins of %g deg)" % (alloc.h_edges[1] - alloc.h_edges[0]))
    ax_h.set_ylabel(r"$\theta_i$ of the slice, deg")
    ax_h.set_title("horizontal slices (vertical: reciprocal images)", fontsize=9)
    fig.suptitle(title or f"{alloc.n_initial} intersection samples + {alloc.n_adaptive} adaptive samples")
    return fig
