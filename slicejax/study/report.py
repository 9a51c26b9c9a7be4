"""The ``placement`` and ``stability`` commands: run the study, then write its tables,
figures and cost report into the output folder."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from slicejax.io.files import atomic_path, atomic_write
from slicejax.study import placement as pl
from slicejax.study import tables as tb
from slicejax.study.framework import command_line, git_commit

__all__ = ["cmd_placement", "cmd_stability", "write_reports", "write_stability", "cost_model"]


def _commit(res) -> str:
    """The commit that computed the results, and the one drawing the reports when different."""
    now = git_commit()
    produced = str(res.attrs.get("git_commits") or res.attrs.get("git_commit") or now).replace(" ", ", ")
    return produced if produced == now else f"{produced}` (results), reports written at `{now}"


# --------------------------------------------------------------------------- cost


def placement_capacity(placement) -> int:
    """U, the samples a placement can reach (build_structure's count), cached on disk: a dense
    placement takes seconds to build and the cost model needs all of a protocol's."""
    from slicejax.io.cache import cache

    c = cache()
    key = f"{placement.e_s:g},{placement.a_s:g},{placement.theta_max:g},{placement.min_step:g}"
    try:
        table = json.loads(c.get("capacity", "placement_capacity", ext=".json"))
    except (TypeError, ValueError):  # TypeError: no entry yet
        table = {}
    if key not in table:
        from slicejax.slices import build_structure

        table[key] = build_structure(placement).n_samples
        c.put("capacity", "placement_capacity", data=json.dumps(table, sort_keys=True).encode(), ext=".json")
    return int(table[key])


def cost_model(res) -> dict:
    """Fit the measured run cost per cell, c0 + c1 * U (CPU seconds; U = the placement's
    reachable samples, which the sampler's work is proportional to), and the compile cost per
    placement, from a results file's timing arrays."""
    cfg = res.config
    M = len(cfg.materials)
    cells_done = res.done & ~res.skipped[None]
    per = (~res.skipped) & cells_done.all(axis=0)  # (A, E, B) computed for every material
    run = (res.task_cpu - res.task_compile)[per] / M  # CPU seconds per cell
    U = np.broadcast_to(res.capacity[:, :, None], per.shape)[per].astype(float)
    ok = U > 0
    out = {"cells": int(cells_done.sum()), "cpu_seconds": float(res.task_cpu.sum()),
           "compile_cpu_seconds": float(res.task_compile.sum()),
           "wall_seconds": float(res.task_seconds.sum())}
    placements = int((res.task_compile.sum(axis=2) > 0).sum())
    out["compiled_placements"] = placements
    out["compile_per_placement"] = out["compile_cpu_seconds"] / max(placements, 1)
    out["cells_per_core_second"] = out["cells"] / max(out["cpu_seconds"], 1e-9)
    out["cells_per_core_second_run"] = out["cells"] / max(out["cpu_seconds"] - out["compile_cpu_seconds"], 1e-9)
    if ok.sum() >= 2:
        X = np.stack([np.ones(ok.sum()), U[ok]], 1)
        c, *_ = np.linalg.lstsq(X, run[ok], rcond=None)
        out["c0"], out["c1"] = float(max(c[0], 0.0)), float(c[1])
    return out


def per_point_cost(q_small: int = 2000, q_large: int = 8000) -> float:
    """CPU seconds per subset point and cell, measured now: reconstruction of one mid-size
    placement (e_s = 16, a_s = 36) at two subset sizes (compiled first, best of 3)."""
    import jax
    import jax.numpy as jnp

    from slicejax.reconstruct import pointwise
    from slicejax.slices import Placement, build_structure

    st = build_structure(Placement(e_s=16, a_s=36))
    rng = np.random.default_rng(0)
    meas = jnp.asarray(st.initial | (rng.random(st.n_samples) < 0.01))
    vals = jnp.asarray(rng.random((st.n_samples, 3)), jnp.zeros(()).dtype)
    from slicejax.grid import FULL_GRID

    t = []
    for q in (q_small, q_large):
        pg = pointwise.point_geometry(st, pl.subset_points(FULL_GRID, q, 1))
        f = jax.jit(pointwise.reconstruct_at).lower(pg, meas, vals).compile()
        jax.block_until_ready(f(pg, meas, vals))
        best = math.inf
        for _ in range(3):
            c = time.process_time()
            jax.block_until_ready(f(pg, meas, vals))
            best = min(best, time.process_time() - c)
        t.append(best)
    return max(t[1] - t[0], 0.0) / (q_large - q_small)


def extrapolate(model: dict, target: pl.StudyConfig, run_cfg: pl.StudyConfig | None = None,
                per_point=per_point_cost) -> dict:
    """Core-hours of a target protocol (its materials, placements and budgets) under the
    fitted cost model. Where both are subset-mode with different subset sizes, the per-point
    reconstruction cost (``per_point``: seconds, or a function measuring it; None: no
    adjustment) adjusts the per-cell constant."""
    n0 = pl.placement_n0(target)
    cells = 0
    run = 0.0
    placements = 0
    M = len(target.materials)
    c0 = model["c0"]
    out: dict = {}
    if (run_cfg is not None and target.evaluation.mode == run_cfg.evaluation.mode == "subset"
            and target.evaluation.n_points != run_cfg.evaluation.n_points and per_point is not None):
        pp = per_point() if callable(per_point) else float(per_point)
        c0 += pp * (target.evaluation.n_points - run_cfg.evaluation.n_points)
        out["per_point_seconds"] = pp
    for ia in range(len(target.a_s)):
        for ie in range(len(target.e_s)):
            k = sum(1 for b in target.budgets if b >= n0[ia, ie])
            if not k:
                continue
            U = placement_capacity(target.placement(ia, ie))
            placements += 1
            cells += k * M
            run += k * M * (c0 + model["c1"] * U)
    comp = placements * model["compile_per_placement"]
    out.update({"cells": cells, "placements": placements, "run_core_hours": run / 3600,
                "compile_core_hours": comp / 3600, "core_hours": (run + comp) / 3600,
                "mode": target.evaluation.mode, "n_points": target.evaluation.n_points})
    return out


def write_cost(out: Path, res, command: str, commit: str, target_path=pl.DEFAULT_CONFIG,
               measure: bool = True) -> dict:
    """cost.md: measured cells per core-second and the extrapolation to the full protocol.
    The per-point cost a subset extrapolation needs is measured now only when ``measure``
    (a run that computed cells); cost.md records it, and a report-only rewrite reuses it."""
    cfg = res.config
    m = cost_model(res)
    lines = tb._header("Cost of the placement study", command, commit, cfg)
    state = partial_state(res)
    if state is not None:
        lines += [state.replace("the tables and figures cover", "Table 1 covers"), ""]
    lines += [
        f"Measured on this run ({res.attrs.get('backend', '?')} backend, {res.attrs.get('device', '?')}, "
        f"x64={res.attrs.get('x64')}): {m['cells']:,} cells in {m['cpu_seconds']:.0f} CPU seconds "
        f"({m['wall_seconds']:.0f} s wall) — **{m['cells_per_core_second']:.3f} cells per core-second** "
        f"({m['cells_per_core_second_run']:.3f} without compilation). Compilation: "
        f"{m['compile_cpu_seconds']:.0f} CPU s for {m['compiled_placements']} placements "
        f"({m['compile_per_placement']:.1f} s each; a persistent-cache hit costs ~1 s).",
        "",
    ]
    if "c1" in m and target_path is not None:
        lines += [f"Cost per cell fitted on the measured tasks: {m['c0']:.3f} s + {m['c1'] * 1e6:.3f} µs × U "
                  "(U: the samples a placement can reach; the sampler's work per step is proportional to it).", ""]
        try:
            target = pl.load_config(target_path)
        except pl.StudyConfigError as e:
            target = None
            lines.append(f"(no extrapolation: {e})")
        if target is not None:
            ex = extrapolate(m, target, cfg, per_point_cost if measure else _recorded_per_point(out))
            m["extrapolation"] = {"config": str(target_path), **ex}
            tev = target.evaluation
            mode = (f"`subset`, {tev.n_points:,} points" if tev.mode == "subset" else "`full`")
            lines += [
                f"**Extrapolation to `{Path(target_path).name}`** ({len(target.materials)} materials, "
                f"{len(target.a_s)} a_s × {len(target.e_s)} e_s, {len(target.budgets)} budgets; "
                f"{ex['cells']:,} cells in {ex['placements']} placements; evaluation {mode}): "
                f"**{ex['core_hours']:.1f} core-hours** ({ex['run_core_hours']:.1f} run + "
                f"{ex['compile_core_hours']:.2f} compile)"
                + (f", the subset-size difference costed at {ex['per_point_seconds'] * 1e6:.1f} µs per point "
                   "and cell (measured now)" if "per_point_seconds" in ex else "")
                + ". The paper: ~1,900 core-hours (20 days × 4 cores) for 20,646 simulated measurements.",
                "",
            ]
            if tev.mode == "full" and cfg.evaluation.mode != "full":
                lines += ["The target scores the full grid: add its per-cell full-grid reconstruction time "
                          "(not measured by a subset run) to the figure above.", ""]
            if "per_point_seconds" in ex:
                lines += [f"<!-- per_point_seconds = {ex['per_point_seconds']!r} -->", ""]
    with atomic_write(Path(out) / "cost.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    return m


def _recorded_per_point(out: Path):
    """The per-point cost an earlier cost.md in ``out`` recorded, or None."""
    import re

    try:
        hit = re.search(r"per_point_seconds = ([0-9.eE+-]+)", (Path(out) / "cost.md").read_text())
    except OSError:
        return None
    return float(hit.group(1)) if hit else None


# --------------------------------------------------------------------------- reports


def write_reports(res, out, command: str, extrapolate_to=pl.DEFAULT_CONFIG, measure: bool = True) -> dict:
    """Table 1, the comparison with the paper, Fig. 6 and the cost report; returns a JSON-able
    summary. An unfinished study reports the budgets whose every cell is done, and says so.
    ``extrapolate_to``: the protocol whose cost cost.md extrapolates (None: none);
    ``measure``: whether a cost the results file does not hold may be measured now (not when
    only rewriting reports)."""
    from slicejax.io.tables import PAPER_TABLE, load_table
    from slicejax.study import figures

    out = Path(out)
    state = partial_state(res)
    full = res
    if state is not None:
        res = restrict_budgets(res, complete_budgets(res))
    cfg = res.config
    commit = _commit(res)
    opt = tb.optimum(res.err)
    rows = tb.table_rows(opt, cfg.a_s, cfg.e_s, cfg.budgets, res.n0)
    tb.write_table1(out, rows, cfg, command, commit)
    paper = load_table(PAPER_TABLE)
    comp = tb.paper_comparison(res.err, opt, cfg.a_s, cfg.e_s, cfg.budgets, paper)
    summ = tb.write_paper_comparison(out, comp, cfg, command, commit, str(PAPER_TABLE.relative_to(pl.ROOT)))
    for which in ("a", "b"):
        fig = figures.fig6(res, which)
        with atomic_path(out / f"fig6{which}.png") as tmp:
            fig.savefig(tmp, format="png")
        fig.clf()
    cost = write_cost(out, full, command, commit, extrapolate_to, measure=measure)
    if state is not None:
        for name in ("table1.md", "paper_comparison.md"):
            _insert_state(out / name, state)
    return {
        "state": "complete" if state is None else "partial",
        "budgets_reported": [int(b) for b in cfg.budgets],
        "table1": [{"n_max": (None if math.isinf(r["n_max"]) else int(r["n_max"])), "e_s": r["e_s"],
                    "a_s": r["a_s"]} for r in rows],
        "paper_comparison": summ,
        "cost": cost,
    }


def _insert_state(path: Path, state: str) -> None:
    """Put the partial-state line under a report's "Produced by" line."""
    lines = path.read_text().split("\n")
    i = next((k for k, ln in enumerate(lines) if ln.startswith("Produced by")), 0)
    lines[i + 1:i + 1] = ["", state]
    with atomic_write(path, "w") as f:
        f.write("\n".join(lines))


def write_stability(res, out, command: str) -> dict:
    """Fig. 17 and Table 3 (paper Sec. 8.4); returns a JSON-able summary."""
    from slicejax.io.tables import PAPER_TABLE, load_table
    from slicejax.study import figures

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = res.config
    commit = _commit(res)
    opt = tb.optimum(res.err)
    loo = tb.leave_one_out(res.err)
    fig = figures.fig17(res, opt, loo)
    with atomic_path(out / "fig17.png") as tmp:
        fig.savefig(tmp, format="png")
    fig.clf()
    pidx = tb.paper_indices(cfg.a_s, cfg.e_s, cfg.budgets, load_table(PAPER_TABLE))
    rows = tb.table3(res.err, opt, loo, cfg.materials, pidx)
    means = tb.write_table3(out, rows, cfg, command, commit)
    changed = [
        {"left_out": m, "budgets_changed": [int(cfg.budgets[b]) for b in range(len(cfg.budgets))
                                            if (o.ia[b], o.ie[b]) != (opt.ia[b], opt.ie[b])]}
        for m, o in zip(cfg.materials, loo)
    ]
    return {"table3": rows, "mean": means["mean"], "loo_mean": means["loo_mean"],
            "paper_table_mean": means["paper_mean"], "leave_one_out_changes": changed}


# --------------------------------------------------------------------------- commands


def complete_budgets(res) -> list[int]:
    """Indices of the budgets whose every cell (material, a_s, e_s) is done or skipped."""
    ok = (res.done | res.skipped[None]).all(axis=(0, 1, 2))
    return [int(b) for b in np.flatnonzero(ok)]


def restrict_budgets(res, ib: list[int]):
    """The study as if it had only the budgets ``ib`` (a partial study's finished rows)."""
    import dataclasses

    cfg = dataclasses.replace(res.config, budgets=tuple(res.config.budgets[b] for b in ib))
    arrays = {k: getattr(res, k)[..., ib] for k in ("err", "se", "n_used", "exhausted", "done",
                                                     "skipped", "task_seconds", "task_cpu", "task_compile")}
    return dataclasses.replace(res, config=cfg, **arrays)


def partial_state(res) -> str | None:
    """One line saying how far an unfinished study got (None when it is complete)."""
    if res.complete:
        return None
    M = len(res.config.materials)
    total = M * int((~res.skipped).sum())
    done = int((res.done & ~res.skipped[None]).sum())
    ib = complete_budgets(res)
    B = len(res.config.budgets)
    upto = (f"the {len(ib)} smallest of {B} budgets (n <= {res.config.budgets[ib[-1]]:,})"
            if ib and ib == list(range(len(ib))) else f"{len(ib)} of {B} budgets")
    return (f"**State: partial.** {done:,} of {total:,} cells done; the tables and figures cover "
            f"{upto}, those whose every cell is done. Resume with the same command.")


_MISMATCH_ADVICE = {"configuration": "use --restart to discard it, or another --out",
                    "precision": "use the same precision or --restart"}
"""How the placement command goes on from each :class:`StoreMismatch` (its ``advice``)."""


def cmd_placement(args) -> int:
    from slicejax.study import placement as pl

    path = pl.QUICK_CONFIG if args.quick else Path(args.config or pl.DEFAULT_CONFIG)
    if args.quick and args.config:
        raise pl.StudyConfigError("give --quick or --config, not both")
    cfg = pl.load_config(path)
    out = Path(args.out or (pl.QUICK_OUT if args.quick else pl.DEFAULT_OUT))
    command = command_line(args)
    if args.report_only:
        if not (out / pl.RESULTS).is_file():
            raise pl.StudyConfigError(f"--report-only: {out / pl.RESULTS}: no such file (run the study first)")
        res = pl.read_results(out)
        diff = pl._config_diff(res.config.to_dict(), cfg.to_dict())
        if diff:
            raise pl.StudyConfigError(f"{out / pl.RESULTS} was made with a different configuration ({diff})")
        summary = {"results": str(out / pl.RESULTS), "tasks_run": 0, "complete": res.complete,
                   "cells_done": int((res.done & ~res.skipped[None]).sum()),
                   "cells_total": len(cfg.materials) * int((~res.skipped).sum()),
                   "cells_skipped": int(res.skipped.sum()) * len(cfg.materials)}
    else:
        if not args.quiet:
            print(f"placement: study {cfg.name!r} from {path}: {len(cfg.materials)} materials x "
                  f"{len(cfg.a_s)} a_s x {len(cfg.e_s)} e_s x {len(cfg.budgets)} budgets "
                  f"({cfg.evaluation.mode} evaluation) -> {out}", file=sys.stderr)
        try:
            summary = pl.run_study(cfg, out, scheduler=args.scheduler, restart=args.restart,
                                   quiet=args.quiet)
        except pl.StoreMismatch as e:
            raise pl.StudyConfigError(f"{e}; {_MISMATCH_ADVICE[e.advice]}") from None
        res = pl.read_results(out)
        if not summary["complete"]:
            print("placement: study incomplete; no tables written (--report-only writes those of the "
                  "finished budgets)", file=sys.stderr)
            return 1
    target = None if args.extrapolate in ("none", "") else Path(args.extrapolate or pl.DEFAULT_CONFIG)
    ib = complete_budgets(res)
    if not ib:
        raise pl.StudyConfigError(f"{out / pl.RESULTS}: no budget has all its cells done yet; nothing to report")
    summary.update(write_reports(res, out, command, target, measure=summary["tasks_run"] > 0))
    if args.json:
        print(json.dumps(summary, default=float))
    else:
        _print_summary(summary, out)
    return 0


def _print_summary(s: dict, out: Path) -> None:
    print(f"results: {s['results']} ({s['cells_done']} cells, {s['cells_skipped']} skipped; "
          f"{s['tasks_run']} tasks run now)")
    print("Table 1 (n <= n_max: e_s, a_s):")
    for r in s["table1"]:
        print(f"  n <= {r['n_max'] if r['n_max'] is not None else 'inf'}: {r['e_s']:g}, {r['a_s']:g}")
    pc = s["paper_comparison"]
    print(f"paper's Table 1: agrees on {pc['agree']} of {pc['budgets']} budgets; mean penalty "
          f"{pc['mean_penalty']:.3f}x over {pc['paper_placement_evaluated']} budgets")
    c = s["cost"]
    line = f"cost: {c['cells_per_core_second']:.3f} cells per core-second"
    if "extrapolation" in c:
        line += f"; full protocol ~{c['extrapolation']['core_hours']:.1f} core-hours"
    print(line)
    print(f"written: {out}/table1.md, table1.csv, paper_comparison.md, fig6a.png, fig6b.png, cost.md")


def cmd_stability(args) -> int:
    src = Path(getattr(args, "from_dir"))
    results = src / pl.RESULTS if src.is_dir() else src
    if not results.is_file():
        raise pl.StudyConfigError(f"{results}: no such file (run `python -m slicejax.study placement` first)")
    res = pl.read_results(src)
    state = partial_state(res)
    if state is not None:
        ib = complete_budgets(res)
        if not ib:
            raise pl.StudyConfigError(f"{src / pl.RESULTS}: no budget has all its cells done yet "
                                      "(rerun the placement command to resume)")
        res = restrict_budgets(res, ib)
    out = Path(args.out or src)
    summ = write_stability(res, out, command_line(args))
    if state is not None:
        _insert_state(out / "table3.md", state)
        summ["state"] = "partial"
    if args.json:
        print(json.dumps(summ, default=float))
    else:
        for r in summ["table3"]:
            print(f"  {r['material']:30s} {r['mean']:.2f}x (leave-one-out {r['loo_mean']:.2f}x)")
        print(f"Table 3 mean: {summ['mean']:.2f}x (leave-one-out {summ['loo_mean']:.2f}x; paper 1.20x)")
        print(f"written: {out}/fig17.png, table3.md, table3.csv")
    return 0
