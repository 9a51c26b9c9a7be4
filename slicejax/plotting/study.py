"""Figures of the placement study: MRE against the budget (the paper's Fig. 6) and the
colour-coded optimal placement per budget with its leave-one-out stability (Fig. 17).
Arrays in, figure out: the study computes the numbers (:mod:`slicejax.study`)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from slicejax.plotting._common import new_figure
from slicejax.plotting.style import METHOD_STYLE, MIN_FONT_PT, log_axis, plain_number, ramp, robust_upper

__all__ = ["mre_curves_figure", "mre_bars_figure", "placement_map_figure", "placement_label"]


def placement_label(e_s: float, a_s: float) -> str:
    """The paper's e_s/a_s notation, degrees."""
    return f"{e_s:g}/{a_s:g}"


def _ylim_log(ax, values, clip: bool) -> tuple[float, float, bool]:
    v = np.asarray([x for arr in values for x in np.ravel(np.asarray(arr, float))
                    if np.isfinite(x) and x > 0], float)
    lo, hi = float(v.min()), float(v.max())
    clipped = False
    if clip:
        hi, clipped = robust_upper(v)
    ax.set_ylim(lo / 1.25, hi * 1.25)
    return lo / 1.25, hi * 1.25, clipped


def mre_curves_figure(panels: Sequence[tuple[str, np.ndarray, Mapping[str, np.ndarray]]], *,
                      se: Sequence[Mapping[str, np.ndarray] | None] | None = None, log_y: bool = True,
                      title: str | None = None, width: float = 12.0, ncols: int | None = None,
                      colours: Mapping[str, str] | None = None, emphasis: str | None = None,
                      clip_outliers: bool = False) -> Figure:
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
        colours: {curve label: colour} (methods: :func:`slicejax.plotting.style.series_colours`);
            default: a viridis ramp without its yellow end (placements).
        emphasis: the curve label drawn thicker and on top (the method under test).
        clip_outliers: on a log MRE axis, let no outlier set the upper limit
            (:func:`~slicejax.plotting.style.robust_upper`): points above it are drawn as
            triangles on the top edge and the panel's title says so.
    """
    if not panels:
        raise ValueError("no panels to draw")
    ncols = len(panels) if ncols is None else max(1, min(int(ncols), len(panels)))
    nrows = -(-len(panels) // ncols)
    panel_w = width / ncols
    fig = new_figure(width, nrows * (panel_w * 0.8) + 0.5)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax in axes[len(panels):]:
        ax.set_axis_off()
    for k, (ax, (name, budgets, curves)) in enumerate(zip(axes, panels)):
        budgets = np.asarray(budgets, float)
        for i, (label, y) in enumerate(curves.items()):
            col = colours.get(label, ramp(i, len(curves))) if colours else ramp(i, len(curves))
            st = METHOD_STYLE["under_test" if label == emphasis else "other"] if emphasis else {}
            y = np.asarray(y, float)
            ax.plot(budgets, y, "-o", color=col, label=label, lw=st.get("lw", 1.5), ms=st.get("ms", 3),
                    zorder=st.get("zorder", 2))
            s = None if se is None or se[k] is None else se[k].get(label)
            if s is not None:
                s = np.asarray(s, float)
                lo = np.maximum(y - 2 * s, y * 1e-3) if log_y else y - 2 * s
                ax.fill_between(budgets, lo, y + 2 * s, color=col, alpha=0.2, lw=0)
        finite = [np.asarray(y, float) for y in curves.values()]
        has_data = any(np.any(np.isfinite(y) & (y > 0)) for y in finite)
        note = ""
        if has_data:
            ax.set_xscale("log")
            drawn = np.any([np.isfinite(y) & (y > 0) for y in finite], axis=0)
            xs = budgets[np.isfinite(budgets) & (budgets > 0) & drawn]
            ax.set_xlim(xs.min() / 1.15, xs.max() * 1.15)
            log_axis(ax.xaxis, xs.min() / 1.15, xs.max() * 1.15, panel_w * 0.8)
            if log_y:
                ax.set_yscale("log")
                lo, hi, clipped = _ylim_log(ax, finite, clip_outliers)
                log_axis(ax.yaxis, lo, hi, panel_w * 0.65)
                if clipped:
                    above = [(budgets[y > hi], label) for label, y in zip(curves, finite) if np.any(y > hi)]
                    for xb, label in above:
                        col = colours.get(label, "k") if colours else ramp(list(curves).index(label), len(curves))
                        ax.plot(xb, np.full(len(xb), hi / 1.02), "^", color=col, ms=6, clip_on=False,
                                zorder=6)
                    n_above = sum(len(xb) for xb, _ in above)
                    if n_above:
                        lim = plain_number(float(f"{hi:.3g}"))
                        note = f"\n(y clipped at {lim} %; {n_above} point{'s' if n_above != 1 else ''} above: ▲)"
        else:
            ax.text(0.5, 0.5, "no values to draw", transform=ax.transAxes, ha="center", va="center", fontsize=9)
        ax.set_xlabel("number of samples n")
        ax.set_ylabel("MRE, %")
        ax.set_title(name + note, fontsize=10)
        ax.grid(alpha=0.3, which="both")
        if nrows == 1 or k == 0:
            ax.legend(fontsize=MIN_FONT_PT)
    if title:
        fig.suptitle(title)
    return fig


def mre_bars_figure(groups: Sequence[tuple[str, Sequence[str], Mapping[str, np.ndarray]]], *,
                    log_y: bool = True, title: str | None = None, width: float | None = None,
                    colours: Mapping[str, str] | None = None, ratio_to: str | None = None) -> Figure:
    """MRE (percent) as grouped bars (the paper's Fig. 9): one panel per entry of ``groups``
    (e.g. per budget), one group of bars per item (material), one bar per series (method).

    Args:
        groups: per panel, (title, item labels (K,), {series label: MRE (K,) in percent});
            NaN leaves a bar out.
        log_y: logarithmic MRE axis.
        title: the figure's title.
        width: figure width in inches (default: from the number of bars).
        colours: {series label: colour} (default: tab10 in order).
        ratio_to: a series label; below each panel, a panel of every other series' MRE
            divided by this one's (log axis, 1 marked), the legend giving each median ratio.
    """
    if not groups:
        raise ValueError("no groups to draw")
    k_max = max(len(items) for _, items, _ in groups)
    s_max = max(len(series) for _, _, series in groups)
    width = width or max(6.0, 0.12 * k_max * s_max + 1.5)
    per = 2 if ratio_to else 1
    fig = new_figure(width, (3.0 if per == 1 else 2.7) * len(groups) * per + 0.6)
    axes = fig.subplots(len(groups) * per, 1, squeeze=False)[:, 0]
    tab = matplotlib.colormaps["tab10"]

    def colour(j, label):
        return colours[label] if colours and label in colours else tab(j % 10)

    for r, (name, items, series) in enumerate(groups):
        ax = axes[r * per]
        x = np.arange(len(items))
        w = 0.8 / max(len(series), 1)
        for j, (label, v) in enumerate(series.items()):
            v = np.asarray(v, float)
            if v.shape != (len(items),):
                raise ValueError(f"series {label!r} has {v.shape} values; expected ({len(items)},)")
            ax.bar(x + (j - (len(series) - 1) / 2) * w, v, w, label=label, color=colour(j, label),
                   edgecolor="black" if label == ratio_to else "none", lw=0.6)
        if log_y:
            ax.set_yscale("log")
        ax.set_title(name, fontsize=10)
        ax.set_ylabel("MRE, %", fontsize=9)
        ax.set_xticks(x, list(items), rotation=60, ha="right", fontsize=MIN_FONT_PT)
        ax.set_xlim(-0.6, len(items) - 0.4)
        ax.grid(alpha=0.3, axis="y", which="both")
        if r == 0:
            ax.legend(fontsize=MIN_FONT_PT, ncol=len(series))
        if ratio_to:
            if ratio_to not in series:
                raise ValueError(f"ratio_to = {ratio_to!r} is not a series of {name!r}")
            ax.tick_params(axis="x", labelbottom=False)
            axr = axes[r * per + 1]
            base = np.asarray(series[ratio_to], float)
            others = [(j, lab) for j, lab in enumerate(series) if lab != ratio_to]
            wr = 0.8 / max(len(others), 1)
            with np.errstate(divide="ignore", invalid="ignore"):
                for q, (j, label) in enumerate(others):
                    ratio = np.asarray(series[label], float) / base
                    ok = np.isfinite(ratio) & (ratio > 0)
                    med = float(np.median(ratio[ok])) if ok.any() else math.nan
                    axr.bar(x + (q - (len(others) - 1) / 2) * wr, ratio, wr, color=colour(j, label),
                            label=f"{label} / {ratio_to}: median {med:.3g}")
            axr.axhline(1.0, color="black", lw=1.0)
            axr.set_yscale("log")
            axr.set_ylabel(f"MRE / MRE({ratio_to})", fontsize=9)
            axr.set_title(f"{name}: ratio to {ratio_to} (> 1: {ratio_to} better)", fontsize=10)
            axr.set_xticks(x, list(items), rotation=60, ha="right", fontsize=MIN_FONT_PT)
            axr.set_xlim(-0.6, len(items) - 0.4)
            axr.grid(alpha=0.3, axis="y", which="both")
            axr.legend(fontsize=MIN_FONT_PT, ncol=len(others))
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
    fig = new_figure(max(width, 0.6 * len(budgets) + 3.0), 1.2 + 0.3 * len(labels))
    ax = fig.subplots()
    ax.imshow(z, aspect="auto", cmap=cmap, vmin=-0.5, vmax=len(uniq) - 0.5, interpolation="nearest")
    for i, row in enumerate(cells):
        for j, c in enumerate(row):
            if c:
                ax.text(j, i, c, ha="center", va="center", fontsize=MIN_FONT_PT)
    ax.set_yticks(range(len(labels)), labels, fontsize=MIN_FONT_PT)
    step = max(1, len(budgets) // 16)
    ax.set_xticks(range(0, len(budgets), step), [f"{int(b)}" for b in budgets[::step]], fontsize=MIN_FONT_PT,
                  rotation=45)
    ax.set_xlabel("number of samples n")
    handles = [Patch(color=cmap(code[c]), label=c) for c in uniq]
    ax.legend(handles=handles, title="e_s/a_s, deg", fontsize=MIN_FONT_PT, title_fontsize=9, loc="upper left",
              bbox_to_anchor=(1.01, 1.0))
    if title:
        fig.suptitle(title)
    return fig
