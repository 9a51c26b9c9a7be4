"""Tables of the placement study: Eq. (3), Table 1, the comparison with the paper's Table 1,
and Table 3 (paper Sec. 6.3 and 8.4).

Everything here works on the ``err[m, a_s, e_s, n]`` array of a results file (NaN where a
cell is missing or skipped) and is plain NumPy. Writers put the command and the git commit
that produced a file at its top.
"""

from __future__ import annotations

import csv
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slicejax.io.files import atomic_write

__all__ = [
    "Optimum",
    "optimum",
    "table_rows",
    "write_table1",
    "paper_comparison",
    "write_paper_comparison",
    "table3",
    "write_table3",
    "leave_one_out",
]


@dataclass(frozen=True)
class Optimum:
    """Eq. (3) per budget.

    Attributes:
        ia, ie: (B,) indices of the optimal a_s, e_s (-1 where no placement has all
            materials' errors at that budget).
        score: (A, E, B) the sum over materials of err / (that material's best err); NaN
            where a placement lacks a material's error (skipped or not computed).
    """

    ia: np.ndarray
    ie: np.ndarray
    score: np.ndarray


def optimum(err: np.ndarray, materials=None) -> Optimum:
    """Eq. (3): for each budget, the placement minimising the sum over materials of its error
    relative to the best error any placement reaches on that material.

    Args:
        err: (M, A, E, B) MRE (any positive unit); NaN where missing or skipped.
        materials: indices of the materials to use (default all; leave-one-out passes all
            but one).

    Returns:
        The :class:`Optimum`. A material's best is taken over the placements that have a
        value for it; a placement competes only where it has a value for every material.
        Ties (exactly equal scores) go to the first placement in (a_s, e_s) order.
    """
    err = np.asarray(err, np.float64)
    if materials is not None:
        err = err[np.asarray(list(materials), int)]
    M, A, E, B = err.shape
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN budgets: best stays NaN
        best = np.nanmin(np.where(np.isfinite(err), err, np.nan).reshape(M, A * E, B), axis=1)
        rel = err / best[:, None, None, :]
    score = rel.sum(axis=0)  # NaN propagates: a missing material disqualifies the placement
    flat = score.reshape(A * E, B)
    ia = np.full(B, -1)
    ie = np.full(B, -1)
    for b in range(B):
        col = flat[:, b]
        if np.isfinite(col).any():
            k = int(np.nanargmin(col))
            ia[b], ie[b] = divmod(k, E)
    return Optimum(ia, ie, score)


def leave_one_out(err: np.ndarray) -> list[Optimum]:
    """Eq. (3) computed once per material with that material left out (paper Sec. 8.4)."""
    M = err.shape[0]
    return [optimum(err, [j for j in range(M) if j != m]) for m in range(M)]


FULL_RANGE = 354_061  # the paper's densest uniform scheme, the top of its budget range


def table_rows(opt: Optimum, a_s, e_s, budgets, n0) -> list[dict]:
    """Table 1 rows ``n <= n_max: e_s, a_s`` from the per-budget optimum.

    Consecutive budgets with the same optimum merge into one row whose ``n_max`` is the
    last such budget; the last row is open (``n_max = inf``) when the budgets reach
    ``FULL_RANGE``, else it ends at the largest budget studied. A budget between two grid
    budgets gets the row of the larger one, except that a row is extended up to one below
    the next row's n0 when that is larger, so every row's placement can take every budget
    it covers (the sparser placement keeps serving until the denser one is possible).

    Returns:
        Dicts with n_max (int or inf), e_s, a_s (degrees), budgets (the grid budgets it
        came from).
    """
    runs: list[dict] = []
    for b, n in enumerate(budgets):
        if opt.ia[b] < 0:
            continue
        key = (float(e_s[opt.ie[b]]), float(a_s[opt.ia[b]]))
        if runs and runs[-1]["key"] == key:
            runs[-1]["budgets"].append(int(n))
        else:
            runs.append({"key": key, "budgets": [int(n)], "n0": int(n0[opt.ia[b], opt.ie[b]])})
    rows = []
    for i, r in enumerate(runs):
        if i == len(runs) - 1:
            # open only when the study reached the densest uniform scheme (354,061 samples);
            # beyond a shorter study's largest budget, users fall back to the paper's table
            n_max: float = math.inf if budgets[-1] >= FULL_RANGE else r["budgets"][-1]
        else:
            n_max = max(r["budgets"][-1], runs[i + 1]["n0"] - 1)
        rows.append({"n_max": n_max, "e_s": r["key"][0], "a_s": r["key"][1], "budgets": r["budgets"]})
    return rows


def _fmt_n(n) -> str:
    return "∞" if math.isinf(n) else f"{int(n)}"


def _header(title: str, command: str, commit: str, cfg) -> list[str]:
    ev = cfg.evaluation
    mode = (f"subset of {ev.n_points:,} grid points (seed {ev.seed})" if ev.mode == "subset"
            else "full grid")
    return [
        f"# {title}",
        "",
        f"Produced by `{command}` at commit `{commit}`.",
        "",
        f"Study `{cfg.name}`: {len(cfg.materials)} materials, a_s ∈ {{{', '.join(f'{a:g}' for a in cfg.a_s)}}}°, "
        f"e_s ∈ {{{', '.join(f'{e:g}' for e in cfg.e_s)}}}°, θmax = {cfg.theta_max:g}°, "
        f"{len(cfg.budgets)} budgets from {cfg.budgets[0]:,} to {cfg.budgets[-1]:,}; "
        f"MRE on the {mode}, {ev.interp} interpolation along slices"
        + (f", decisions and reconstruction on {ev.transform}(f + d), d = {ev.transform_rel:g} x the "
           "channel's largest intersection value." if getattr(ev, "transform", "none") != "none" else "."),
        "",
    ]


def write_table1(out: Path, rows: list[dict], cfg, command: str, commit: str) -> None:
    """table1.csv (``n_max,e_s,a_s``, read by ``slicejax plan/simulate --table``) and
    table1.md in the paper's form."""
    out = Path(out)
    with atomic_write(out / "table1.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["n_max", "e_s", "a_s"])
        for r in rows:
            w.writerow([_fmt_n(r["n_max"]).replace("∞", "inf"), f"{r['e_s']:g}", f"{r['a_s']:g}"])
    lines = _header("Table 1: optimal slice placement per budget (Eq. (3))", command, commit, cfg)
    lines += [
        "A row applies to budgets n ≤ its threshold (and above the previous row's). Thresholds are "
        "the last budget of the study's grid with that optimum, raised where needed to one below "
        "the next row's n0 so that every row's placement can take every budget it covers.",
        "",
        "| n ≤ | e_s | a_s | grid budgets with this optimum |",
        "|---:|---:|---:|---|",
    ]
    for r in rows:
        bs = r["budgets"]
        span = f"{bs[0]:,}" if len(bs) == 1 else f"{bs[0]:,} – {bs[-1]:,} ({len(bs)})"
        lines.append(f"| {_fmt_n(r['n_max'])} | {r['e_s']:g}° | {r['a_s']:g}° | {span} |")
    with atomic_write(out / "table1.md", "w") as f:
        f.write("\n".join(lines) + "\n")


def _index(values, x) -> int:
    for i, v in enumerate(values):
        if abs(float(v) - float(x)) < 1e-9:
            return i
    return -1


def paper_comparison(err: np.ndarray, opt: Optimum, a_s, e_s, budgets, paper_table) -> list[dict]:
    """Per budget: the study's optimum, the paper's Table 1 placement, whether they agree,
    and the mean MRE penalty of the paper's placement (its error over the study optimum's,
    averaged over materials; NaN where the paper's placement is not in this study's grid or
    was not computed at that budget).

    Args:
        err: (M, A, E, B).
        opt: :func:`optimum` of err.
        paper_table: rows (n_max, e_s, a_s) as :func:`slicejax.io.tables.load_table` gives.
    """
    out = []
    for b, n in enumerate(budgets):
        pe, pa = next((e, a) for n_max, e, a in paper_table if n <= n_max)
        row = {"n": int(n), "paper_e_s": pe, "paper_a_s": pa, "study_e_s": math.nan,
               "study_a_s": math.nan, "agree": False, "in_grid": False, "study_mre": math.nan,
               "paper_mre": math.nan, "ratio": math.nan}
        if opt.ia[b] >= 0:
            ia, ie = opt.ia[b], opt.ie[b]
            row.update(study_e_s=float(e_s[ie]), study_a_s=float(a_s[ia]))
            row["agree"] = (abs(row["study_e_s"] - pe) < 1e-9 and abs(row["study_a_s"] - pa) < 1e-9)
            s = err[:, ia, ie, b]
            row["study_mre"] = float(np.mean(s))
            ja, je = _index(a_s, pa), _index(e_s, pe)
            row["in_grid"] = ja >= 0 and je >= 0
            if row["in_grid"]:
                p = err[:, ja, je, b]
                if np.isfinite(p).all():
                    row["paper_mre"] = float(np.mean(p))
                    row["ratio"] = float(np.mean(p / s))
        out.append(row)
    return out


def write_paper_comparison(out: Path, comp: list[dict], cfg, command: str, commit: str,
                           paper_source: str) -> dict:
    """paper_comparison.csv/.md; returns the summary (budgets agreeing, mean penalty)."""
    out = Path(out)
    keys = ["n", "study_e_s", "study_a_s", "paper_e_s", "paper_a_s", "agree", "study_mre",
            "paper_mre", "ratio"]
    with atomic_write(out / "paper_comparison.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys)
        for r in comp:
            w.writerow([("" if isinstance(r[k], float) and math.isnan(r[k]) else
                         (int(r[k]) if k == "agree" else (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k])))
                        for k in keys])
    valid = [r for r in comp if math.isfinite(r["study_e_s"])]
    agree = [r for r in valid if r["agree"]]
    ratios = [r["ratio"] for r in valid if math.isfinite(r["ratio"])]
    summary = {
        "budgets": len(valid),
        "agree": len(agree),
        "agree_budgets": [r["n"] for r in agree],
        "paper_placement_evaluated": len(ratios),
        "mean_penalty": float(np.mean(ratios)) if ratios else math.nan,
        "max_penalty": float(np.max(ratios)) if ratios else math.nan,
    }
    lines = _header("This study's Table 1 against the paper's", command, commit, cfg)
    lines += [
        f"Paper's table: `{paper_source}`. For each budget n of the grid: the study's optimum "
        "(Eq. (3)), the paper's placement for n, and the mean over materials of "
        "MRE(paper's placement) / MRE(study's optimum) — the penalty of using the paper's "
        "table instead of this study's (1.00× where they agree; n/a where the paper's "
        "placement is not in this study's grid, or its n0 exceeds n).",
        "",
        f"**Agreement: {summary['agree']} of {summary['budgets']} budgets** "
        f"({', '.join(f'{n:,}' for n in summary['agree_budgets']) or 'none'}). "
        + (f"**Mean penalty {summary['mean_penalty']:.3f}×** (max {summary['max_penalty']:.3f}×) over the "
           f"{summary['paper_placement_evaluated']} budgets where the paper's placement was evaluated."
           if ratios else "The paper's placements were not evaluated at any budget."),
        "",
        "| n | study e_s/a_s | paper e_s/a_s | agree | mean MRE study (%) | mean MRE paper (%) | penalty |",
        "|---:|---:|---:|:---:|---:|---:|---:|",
    ]
    for r in comp:
        st = (f"{r['study_e_s']:g}°/{r['study_a_s']:g}°" if math.isfinite(r["study_e_s"]) else "—")
        pen = (f"{r['ratio']:.3f}×" if math.isfinite(r["ratio"])
               else ("n/a (not in grid)" if not r["in_grid"] else "n/a"))
        pm = f"{r['paper_mre']:.2f}" if math.isfinite(r["paper_mre"]) else "—"
        sm = f"{r['study_mre']:.2f}" if math.isfinite(r["study_mre"]) else "—"
        lines.append(f"| {r['n']:,} | {st} | {r['paper_e_s']:g}°/{r['paper_a_s']:g}° | "
                     f"{'yes' if r['agree'] else 'no'} | {sm} | {pm} | {pen} |")
    with atomic_write(out / "paper_comparison.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    return summary


def _ratio_to_best(err, m, ia, ie):
    """Per budget, err of material m at placement (ia[b], ie[b]) over its own best (NaN where
    there is no placement or no value)."""
    _, A, E, B = err.shape
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        best = np.nanmin(err[m].reshape(A * E, B), axis=0)
    r = np.full(B, np.nan)
    for b in range(B):
        if ia[b] >= 0:
            r[b] = err[m, ia[b], ie[b], b] / best[b]
    return r


def table3(err: np.ndarray, opt: Optimum, loo: list[Optimum], materials, paper_idx=None) -> list[dict]:
    """Table 3: per material, the MRE of the table's placement over that material's own
    best placement, averaged over the budgets (the paper's protocol: the table from all
    materials), plus the same with the table recomputed without the material (leave-one-out:
    the honest test for a new material) and, where given, with the paper's Table 1.

    Args:
        err: (M, A, E, B).
        opt: Eq. (3) over all materials; loo: one :class:`Optimum` per left-out material.
        materials: names.
        paper_idx: optional (ia, ie) arrays (B,) of the paper's placement per budget (-1
            where it is not in the grid).

    Returns:
        One dict per material: name, mean, max (table), loo_mean, loo_max, paper_mean.
    """
    out = []
    for m, name in enumerate(materials):
        r = _ratio_to_best(err, m, opt.ia, opt.ie)
        rl = _ratio_to_best(err, m, loo[m].ia, loo[m].ie)
        row = {"material": name, "mean": float(np.nanmean(r)) if np.isfinite(r).any() else math.nan,
               "max": float(np.nanmax(r)) if np.isfinite(r).any() else math.nan,
               "loo_mean": float(np.nanmean(rl)) if np.isfinite(rl).any() else math.nan,
               "loo_max": float(np.nanmax(rl)) if np.isfinite(rl).any() else math.nan,
               "paper_mean": math.nan, "budgets": int(np.isfinite(r).sum())}
        if paper_idx is not None:
            rp = _ratio_to_best(err, m, *paper_idx)
            if np.isfinite(rp).any():
                row["paper_mean"] = float(np.nanmean(rp))
                row["paper_budgets"] = int(np.isfinite(rp).sum())
        out.append(row)
    return out


def write_table3(out: Path, rows: list[dict], cfg, command: str, commit: str) -> dict:
    """table3.csv/.md; returns the means."""
    out = Path(out)
    keys = ["material", "mean", "max", "loo_mean", "loo_max", "paper_mean"]
    with atomic_write(out / "table3.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys)
        for r in rows:
            w.writerow([r[k] if k == "material" else ("" if math.isnan(r[k]) else f"{r[k]:.6g}")
                        for k in keys])

        def mean(k):
            v = [r[k] for r in rows if math.isfinite(r[k])]
            return float(np.mean(v)) if v else math.nan

        means = {k: mean(k) for k in keys[1:]}
        w.writerow(["mean"] + ["" if math.isnan(means[k]) else f"{means[k]:.6g}" for k in keys[1:]])
    lines = _header("Table 3: increase in MRE using the table's placement instead of the best one",
                    command, commit, cfg)

    def x(v):
        return f"{v:.2f}×" if math.isfinite(v) else "—"

    lines += [
        "Per material: MRE of the placement Table 1 (Eq. (3)) gives for a budget, over the MRE of "
        "that material's own best placement at the same budget, averaged over the study's "
        "budgets (log-spaced, so an average over log n). *table*: Table 1 from all materials "
        "(the paper's protocol; paper mean 1.20×, max 1.49×); *leave-one-out*: Table 1 recomputed "
        "without the material, as for a newly measured material; *paper's table*: the paper's "
        "Table 1 placements, over the budgets where they are in this study's grid.",
        "",
        f"**Mean over materials: {x(means['mean'])}** (leave-one-out {x(means['loo_mean'])}; paper 1.20×).",
        "",
        "| material | table: mean | table: max | leave-one-out: mean | leave-one-out: max | paper's table: mean |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['material']} | {x(r['mean'])} | {x(r['max'])} | {x(r['loo_mean'])} | "
                     f"{x(r['loo_max'])} | {x(r['paper_mean'])} |")
    lines.append(f"| **mean** | **{x(means['mean'])}** | {x(means['max'])} | {x(means['loo_mean'])} | "
                 f"{x(means['loo_max'])} | {x(means['paper_mean'])} |")
    with atomic_write(out / "table3.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    return means


def paper_indices(a_s, e_s, budgets, paper_table) -> tuple[np.ndarray, np.ndarray]:
    """(ia, ie) of the paper's Table 1 placement per budget, -1 where not in the grid."""
    ia = np.full(len(budgets), -1)
    ie = np.full(len(budgets), -1)
    for b, n in enumerate(budgets):
        pe, pa = next((e, a) for n_max, e, a in paper_table if n <= n_max)
        ja, je = _index(a_s, pa), _index(e_s, pe)
        if ja >= 0 and je >= 0:
            ia[b], ie[b] = ja, je
    return ia, ie
