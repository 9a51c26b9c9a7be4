"""Figures of the placement study: MRE against the budget (the paper's Fig. 6) and the
colour-coded optimal placement per budget with its leave-one-out stability (Fig. 17).
Arrays in, figure out: the study computes the numbers (:mod:`slicejax.study`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import NullFormatter, ScalarFormatter

from slicejax.plotting._common import new_figure

__all__ = ["mre_curves_figure", "mre_bars_figure", "placement_map_figure", "placement_label"]


def placement_label(e_s: float, a_s: float) -> str:
    """The paper's e_s/a_s notation, degrees."""
    return f"{e_s:g}/{a_s:g}"


def mre_curves_figure(panels: Sequence[tuple[str, np.ndarray, Mapping[str, np.ndarray]]], *,
                      se: Sequence[Mapping[str, np.ndarray] | None] | None = None, log_y: bool = True,
                      title: str | None = None, width: float = 12.0, ncols: int | None = None) -> Figure:
    """MRE (percent) as a function of the number of samples, one curve per placement (or
    per method).

    Args:
        panels: per panel, (title, budgets (B,), {curve label: MRE (B,) in percent}); NaN
            entries (cells not run or n < n0) leave gaps. Fig. 6 has two panels: a_s varied
            at e_s = 14 deg, e_s varied at a_s = 20 deg.
        se: optional standard errors per panel, same keys (drawn as +-2 SE bands).
        log_y: logarithmic MRE axis.
        title: the figure's title.
        width: figure width in inches.
        ncols: panels per row (default: all in one row); with several rows only the first
            panel carries the legend.
    """
    if not panels:
        raise ValueError("no panels to draw")
    ncols = len(panels) if ncols is None else max(1, min(int(ncols), len(panels)))
    nrows = -(-len(panels) // ncols)
    fig = new_figure(width, nrows * (width / ncols * 0.8) + 0.5)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax in axes[len(panels):]:
        ax.set_axis_off()
    for k, (ax, (name, budgets, curves)) in enumerate(zip(axes, panels)):
        budgets = np.asarray(budgets, float)
        cmap = matplotlib.colormaps["viridis"]
        for i, (label, y) in enumerate(curves.items()):
            col = cmap(i / max(len(curves) - 1, 1))
            y = np.asarray(y, float)
            ax.plot(budgets, y, "-o", ms=3, color=col, label=label)
            s = None if se is None or se[k] is None else se[k].get(label)
            if s is not None:
                s = np.asarray(s, float)
                lo = np.maximum(y - 2 * s, y * 1e-3) if log_y else y - 2 * s
                ax.fill_between(budgets, lo, y + 2 * s, color=col, alpha=0.2, lw=0)
        has_data = any(np.any(np.isfinite(np.asarray(y, float)) & (np.asarray(y, float) > 0))
                       for y in curves.values())
        if has_data:
            ax.set_xscale("log")
            # plain numbers on the budget axis; log minor labels (2x10^3 ...) collide
            ax.xaxis.set_major_formatter(ScalarFormatter())
            ax.xaxis.set_minor_formatter(NullFormatter())
            if log_y:
                ax.set_yscale("log")
        else:
            ax.text(0.5, 0.5, "no values to draw", transform=ax.transAxes, ha="center", va="center", fontsize=9)
        ax.set_xlabel("number of samples n")
        ax.set_ylabel("MRE, %")
        ax.set_title(name, fontsize=10)
        ax.grid(alpha=0.3, which="both")
        if nrows == 1 or k == 0:
            ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return fig


def mre_bars_figure(groups: Sequence[tuple[str, Sequence[str], Mapping[str, np.ndarray]]], *,
                    log_y: bool = True, title: str | None = None, width: float | None = None) -> Figure:
    """MRE (percent) as grouped bars (the paper's Fig. 9): one panel per entry of ``groups``
    (e.g. per budget), one group of bars per item (material), one bar per series (method).

    Args:
        groups: per panel, (title, item labels (K,), {series label: MRE (K,) in percent});
            NaN leaves a bar out.
        log_y: logarithmic MRE axis.
        title: the figure's title.
        width: figure width in inches (default: from the number of bars).
    """
    if not groups:
        raise ValueError("no groups to draw")
    k_max = max(len(items) for _, items, _ in groups)
    s_max = max(len(series) for _, _, series in groups)
    width = width or max(6.0, 0.12 * k_max * s_max + 1.5)
    fig = new_figure(width, 3.0 * len(groups) + 0.6)
    axes = fig.subplots(len(groups), 1, squeeze=False)[:, 0]
    cmap = matplotlib.colormaps["tab10"]
    for r, (ax, (name, items, series)) in enumerate(zip(axes, groups)):
        x = np.arange(len(items))
        w = 0.8 / max(len(series), 1)
        for j, (label, v) in enumerate(series.items()):
            v = np.asarray(v, float)
            if v.shape != (len(items),):
                raise ValueError(f"series {label!r} has {v.shape} values; expected ({len(items)},)")
            ax.bar(x + (j - (len(series) - 1) / 2) * w, v, w, label=label, color=cmap(j % 10))
        if log_y:
            ax.set_yscale("log")
        ax.set_title(name, fontsize=9)
        ax.set_ylabel("MRE, %", fontsize=8)
        ax.set_xticks(x, list(items), rotation=60, ha="right", fontsize=6)
        ax.grid(alpha=0.3, axis="y", which="both")
        if r == 0:
            ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return fig


def placement_map_figure(budgets: np.ndarray, rows: Mapping[str, Sequence[str]], *,
                         title: str | None = None, width: float = 12.0) -> Figure:
    """The optimal placement per budget as colour-coded cells (Fig. 17): one row per
    variant (e.g. "all materials", then each material left out), one column per budget,
    one colour per placement label (e.g. "14/36" for e_s/a_s).

    Args:
        budgets: (B,) budgets, the columns.
        rows: {row label: (B,) placement labels}; "" or None marks a cell without a result.
        title: the figure's title.
        width: figure width in inches.
    """
    budgets = np.asarray(budgets)
    labels = list(rows)
    cells = [[(c or "") for c in rows[r]] for r in labels]
    if any(len(c) != len(budgets) for c in cells):
        raise ValueError("every row needs one placement per budget")
    uniq = sorted({c for row in cells for c in row if c},
                  key=lambda s: tuple(-float(x) for x in s.split("/")) if "/" in s else (0.0,))
    code = {c: i for i, c in enumerate(uniq)}
    z = np.array([[code.get(c, np.nan) for c in row] for row in cells], float)
    cmap = matplotlib.colormaps["tab20"].resampled(max(len(uniq), 1))
    fig = new_figure(width, 0.9 + 0.28 * len(labels))
    ax = fig.subplots()
    ax.imshow(z, aspect="auto", cmap=cmap, vmin=-0.5, vmax=len(uniq) - 0.5, interpolation="nearest")
    for i, row in enumerate(cells):
        for j, c in enumerate(row):
            if c:
                ax.text(j, i, c, ha="center", va="center", fontsize=5.5)
    ax.set_yticks(range(len(labels)), labels, fontsize=7)
    step = max(1, len(budgets) // 16)
    ax.set_xticks(range(0, len(budgets), step), [f"{int(b)}" for b in budgets[::step]], fontsize=7,
                  rotation=45)
    ax.set_xlabel("number of samples n")
    handles = [Patch(color=cmap(code[c]), label=c) for c in uniq]
    ax.legend(handles=handles, title="e_s/a_s, deg", fontsize=6, title_fontsize=7, loc="upper left",
              bbox_to_anchor=(1.01, 1.0))
    if title:
        fig.suptitle(title)
    return fig
