"""Figures of the placement study (matplotlib, Agg backend): Fig. 6 (MRE vs budget) and
Fig. 17 (optimal placement per budget, leave-one-out). Functions return Figures; callers
save them."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

__all__ = ["fig6", "fig17"]


def _nearest(values, x) -> tuple[int, bool]:
    v = np.asarray(values, float)
    i = int(np.argmin(np.abs(v - x)))
    return i, bool(abs(v[i] - x) < 1e-9)


def fig6(results, which: str = "a") -> Figure:
    """Fig. 6: MRE (percent) against the budget n, averaged over materials, log-log.

    Args:
        results: :class:`slicejax.study.placement.Results`.
        which: "a" (one curve per a_s at e_s = config fig6_e_s, paper 14°) or "b" (one per
            e_s at a_s = config fig6_a_s, paper 20°). When the fixed value is not in the
            study's grid the nearest one is used and the title says so.

    A point is drawn where every material has a value; the band is +-1 standard error of the
    material mean from the subset evaluation (it does not include the spread between
    materials).
    """
    cfg = results.config
    err, se = results.err, results.se
    n = np.asarray(cfg.budgets, float)
    M = err.shape[0]
    fig, ax = plt.subplots(figsize=(6.4, 4.6), dpi=110)
    if which == "a":
        fixed, ok = _nearest(cfg.e_s, cfg.fig6_e_s)
        series = [(f"a_s = {a:g}°", err[:, i, fixed], se[:, i, fixed]) for i, a in enumerate(cfg.a_s)]
        title = f"(a) e_s = {cfg.e_s[fixed]:g}°" + ("" if ok else f" (nearest to {cfg.fig6_e_s:g}°)")
    elif which == "b":
        fixed, ok = _nearest(cfg.a_s, cfg.fig6_a_s)
        series = [(f"e_s = {e:g}°", err[:, fixed, j], se[:, fixed, j]) for j, e in enumerate(cfg.e_s)]
        title = f"(b) a_s = {cfg.a_s[fixed]:g}°" + ("" if ok else f" (nearest to {cfg.fig6_a_s:g}°)")
    else:
        raise ValueError(f"which = {which!r}: use 'a' or 'b'")
    colors = plt.cm.viridis(np.linspace(0, 0.92, max(len(series), 2)))
    for (label, e, s), c in zip(series, colors):
        good = np.isfinite(e).all(axis=0)
        if not good.any():
            continue
        mean = e[:, good].mean(axis=0)
        band = np.sqrt(np.nansum(s[:, good] ** 2, axis=0)) / M
        ax.plot(n[good], mean, "o-", ms=3, lw=1.4, color=c, label=label)
        ax.fill_between(n[good], np.maximum(mean - band, 1e-9), mean + band, color=c, alpha=0.2, lw=0)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("number of samples n")
    ax.set_ylabel(f"MRE (%), mean of {M} materials")
    ax.set_title(f"Fig. 6{title}", fontsize=10)
    ax.grid(True, which="both", alpha=0.25)
    if ax.lines:
        ax.legend(fontsize=8, frameon=False)
    else:
        ax.text(0.5, 0.5, "no placement of this series has values", transform=ax.transAxes,
                ha="center", va="center", fontsize=9)
    fig.tight_layout()
    return fig


def _edges(n: np.ndarray) -> np.ndarray:
    """Cell edges at geometric midpoints between budgets (the x axis is logarithmic)."""
    n = np.asarray(n, float)
    if len(n) == 1:
        return np.array([n[0] / 1.2, n[0] * 1.2])
    mid = np.sqrt(n[1:] * n[:-1])
    return np.concatenate([[n[0] ** 2 / mid[0]], mid, [n[-1] ** 2 / mid[-1]]])


def fig17(results, opt, loo) -> Figure:
    """Fig. 17: colour strips of the optimal e_s/a_s per budget; the top row from all
    materials, each other row with one material left out.

    Args:
        results: the study's results.
        opt: :func:`slicejax.study.tables.optimum` over all materials.
        loo: :func:`slicejax.study.tables.leave_one_out`.
    """
    cfg = results.config
    rows = [("all materials", opt)] + [(f"without {m}", o) for m, o in zip(cfg.materials, loo)]
    # one colour per placement that is optimal somewhere, ordered dense -> sparse
    used = sorted({(int(o.ia[b]), int(o.ie[b])) for _, o in rows for b in range(len(o.ia)) if o.ia[b] >= 0},
                  key=lambda k: (cfg.a_s[k[0]], cfg.e_s[k[1]]))
    code = {k: i for i, k in enumerate(used)}
    grid = np.full((len(rows), len(cfg.budgets)), np.nan)
    for r, (_, o) in enumerate(rows):
        for b in range(len(o.ia)):
            if o.ia[b] >= 0:
                grid[r, b] = code[(int(o.ia[b]), int(o.ie[b]))]
    base = plt.cm.tab20(np.linspace(0, 1, 20))
    cmap = ListedColormap(base[[(2 * i) % 20 + (2 * i) // 20 for i in range(max(len(used), 1))]])
    fig, ax = plt.subplots(figsize=(8.0, 0.8 + 0.32 * len(rows)), dpi=110)
    x = _edges(np.asarray(cfg.budgets))
    y = np.arange(len(rows) + 1)
    ax.pcolormesh(x, y, np.ma.masked_invalid(grid), cmap=cmap, vmin=-0.5,
                  vmax=max(len(used), 1) - 0.5, edgecolors="white", linewidth=0.3)
    ax.axhline(1, color="black", lw=1.2)
    ax.set_xscale("log")
    ax.set_xlim(x[0], x[-1])
    ax.set_ylim(len(rows), 0)
    ax.set_yticks(np.arange(len(rows)) + 0.5)
    ax.set_yticklabels([r[0] for r in rows], fontsize=7)
    ax.set_xlabel("number of samples n")
    ax.set_title("Fig. 17: optimal e_s/a_s per budget (Eq. (3)); rows below the line leave one "
                 "material out", fontsize=9)
    handles = [Patch(color=cmap(code[k]), label=f"{cfg.e_s[k[1]]:g}/{cfg.a_s[k[0]]:g}") for k in used]
    ax.legend(handles=handles, title="e_s/a_s", fontsize=7, title_fontsize=7, frameon=False,
              loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    return fig
