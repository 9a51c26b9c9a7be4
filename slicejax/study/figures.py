"""The studies' figures: the numbers each figure shows, drawn by :mod:`slicejax.plotting`
(every figure a study checks in comes from those functions).

* :func:`fig6`: placement study, mean MRE against n per a_s (a) or per e_s (b);
* :func:`fig17`: placement study, the optimal e_s/a_s per budget and its leave-one-out rows;
* :func:`fig8`, :func:`fig9`: comparison study, MRE against n per material and per method,
  and bars at the table budgets with their ratio to slices;
* :func:`fig10`: comparison study, sphere renderings per method and their per-pixel ΔE00.

Every method has one colour in all of them (:data:`slicejax.plotting.METHOD_COLOURS`); the
method under test (slices) is drawn thicker, on top, outlined.
"""

from __future__ import annotations

import math

import numpy as np
from matplotlib.figure import Figure

from slicejax import plotting
from slicejax.plotting import METHOD_COLOURS, series_colours
from slicejax.plotting.style import UNDER_TEST

__all__ = ["fig6", "fig17", "fig8", "fig9", "fig10", "METHOD_COLOURS"]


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

    A point is drawn where every material has a value; the band is +-2 standard errors of
    the material mean from the subset evaluation (it does not include the spread between
    materials; zero with the full grid). Outliers (a placement far from its optimum at a
    small budget can reach thousands of percent) do not set the MRE range: points above it
    are marked on the top edge and the panel's title gives the clip.
    """
    cfg = results.config
    err, se = np.asarray(results.err, float), np.asarray(results.se, float)
    M = err.shape[0]
    complete = np.isfinite(err).all(axis=0)
    mean = np.where(complete, err.mean(axis=0), np.nan)                    # (A, E, B)
    band = np.where(complete, np.sqrt(np.nansum(se ** 2, axis=0)) / M, np.nan)
    if which == "a":
        fixed, ok = _nearest(cfg.e_s, cfg.fig6_e_s)
        keys = [(f"a_s = {a:g}°", (i, fixed)) for i, a in enumerate(cfg.a_s)]
        title = f"(a) e_s = {cfg.e_s[fixed]:g}°" + ("" if ok else f" (nearest to {cfg.fig6_e_s:g}°)")
    elif which == "b":
        fixed, ok = _nearest(cfg.a_s, cfg.fig6_a_s)
        keys = [(f"e_s = {e:g}°", (fixed, j)) for j, e in enumerate(cfg.e_s)]
        title = f"(b) a_s = {cfg.a_s[fixed]:g}°" + ("" if ok else f" (nearest to {cfg.fig6_a_s:g}°)")
    else:
        raise ValueError(f"which = {which!r}: use 'a' or 'b'")
    curves = {label: mean[ix] for label, ix in keys}
    bands = {label: band[ix] for label, ix in keys}
    return plotting.mre_curves_figure([(f"Fig. 6{title}", np.asarray(cfg.budgets), curves)], se=[bands],
                                      title=f"mean MRE over {M} materials", width=6.4, clip_outliers=True)


def fig17(results, opt, loo) -> Figure:
    """Fig. 17: the optimal e_s/a_s per budget; the top row from all materials, each other
    row with one material left out.

    Args:
        results: the study's results.
        opt: :func:`slicejax.study.tables.optimum` over all materials.
        loo: :func:`slicejax.study.tables.leave_one_out`.
    """
    cfg = results.config

    def labels(o):
        return [plotting.placement_label(cfg.e_s[o.ie[b]], cfg.a_s[o.ia[b]]) if o.ia[b] >= 0 else ""
                for b in range(len(o.ia))]

    rows = {"all materials": labels(opt)}
    rows.update({f"without {m}": labels(o) for m, o in zip(cfg.materials, loo)})
    return plotting.placement_map_figure(
        np.asarray(cfg.budgets), rows, width=10.0,
        title="Fig. 17: optimal e_s/a_s per budget (Eq. (3)); rows after the first leave one material out")


def _mre(cells, material, method, n):
    return next((c["mre_percent"] for c in cells if c["material"] == material and c["method"] == method
                 and c["n"] == n), math.nan)


def fig8(cells, materials, methods, labels, budgets) -> Figure:
    """Fig. 8: MRE against the number of samples, one panel per material, one curve per
    method. ``cells``: the comparison study's cells (dicts with material, method, n,
    mre_percent); ``labels``: method -> legend label; ``budgets``: the curve's n."""
    budgets = np.asarray(sorted(budgets), float)
    panels = [(m, budgets, {labels[meth]: np.array([_mre(cells, m, meth, n) for n in budgets])
                            for meth in methods}) for m in materials]
    return plotting.mre_curves_figure(panels, ncols=4, width=13.0,
                                      title="Fig. 8: MRE against the number of samples",
                                      colours=series_colours(methods, labels),
                                      emphasis=labels.get(UNDER_TEST))


def fig9(cells, materials, methods, labels, budgets) -> Figure:
    """Fig. 9: MRE per material and method as bars, one panel per budget, each followed by
    the other methods' MRE divided by slices' (the paper's claim is a ratio)."""
    groups = [(f"{int(n):,} samples", list(materials),
               {labels[meth]: np.array([_mre(cells, m, meth, n) for m in materials]) for meth in methods})
              for n in budgets]
    return plotting.mre_bars_figure(groups, title="Fig. 9: MRE at the table budgets",
                                    colours=series_colours(methods, labels),
                                    ratio_to=labels.get(UNDER_TEST) if UNDER_TEST in methods else None)


def fig10(material: str, n: int, comparisons, labels, *, background: float = 0.15) -> Figure:
    """Fig. 10: the reference sphere and one per method (point lights), anti-aliased on the
    renderer's grey backdrop, above each method's per-pixel ΔE00 on one colour scale for
    the row; the caption gives mean ΔE00 and PSNR (the numbers of ``fig10_*.json``).

    Args:
        material: the material's name (title).
        n: the budget (title).
        comparisons: {method: :class:`slicejax.render.Comparison`} against the same
            reference, in drawing order.
        labels: method -> heading.
        background: the backdrop's grey (display value; ``slicejax render``'s default).
    """
    if not comparisons:
        raise ValueError("no renderings to show")
    comps = [(m, c) for m, c in comparisons.items()]
    ref = np.asarray(comps[0][1].reference)
    cov = plotting.sphere_coverage(ref.shape[0]) if ref.shape[0] == ref.shape[1] else None
    cap = "   ".join(f"{labels[m]}: dE {float(c.delta_e_mean):.2f} / {float(c.psnr_db):.1f} dB" for m, c in comps)
    return plotting.render_comparison_figure(
        ref, [(labels[m], np.asarray(c.test)) for m, c in comps], [np.asarray(c.delta_e) for _, c in comps],
        coverage=cov, background=background, colours=[plotting.method_colour(m) for m, _ in comps],
        caption=cap, title=f"{material}: {n} samples (point lights)")
