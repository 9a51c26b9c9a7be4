"""``python -m slicejax.study acquisition``: MRE of adaptive acquisition + reconstruction per
material, budget, method (slices with horizontal/vertical slices, or the paper's Ref. [2]
variant), value transform and interpolation along slices, on the full evaluation grid. The placement for each
budget comes from the paper's Table 1 (the study's own table when ``--table`` names it).

Every row is journaled to ``rows.jsonl`` in ``--out`` (default ``studies/acquisition/``) as
its task finishes (a task: one material, budget, method and transform, all interpolations),
keyed by the placement table's content, so a rerun after a kill computes only the missing
rows. At the end ``results.csv`` and ``results.md`` (with the command and the commits that
computed the rows) are written from the journal, in the order of the options.
"""

from __future__ import annotations

import csv
import functools
import time
from pathlib import Path
from typing import NamedTuple

from slicejax.defaults import DEFAULT_TRANSFORM, DEFAULT_TRANSFORM_REL, INTERPOLATIONS
from slicejax.errors import OneLineError
from slicejax.study.framework import (
    JournalStore,
    Study,
    adopt_x64,
    command_line,
    executor,
    file_digest,
    fingerprint,
    git_commit,
    remote_x64,
    run,
)

__all__ = ["register", "run_study", "AcqTask", "compute_rows", "ROWS"]

ROWS = "rows.jsonl"


class AcqTask(NamedTuple):
    """One simulated acquisition: a material at a budget with a method and value transform;
    its rows are one per interpolation."""

    material: str
    n: int
    method: str
    transform: str  # "none" or "log:REL"
    interps: tuple[str, ...]

    @property
    def record_keys(self) -> tuple:
        return tuple((self.material, self.n, self.method, self.transform, i) for i in self.interps)


_STAMP = ("config", "commit")  # journal fields that are not the row's


def _row_key(r: dict) -> tuple:
    return (r["material"], r["n"], r["method"], r.get("transform", "none"), r["interp"])


_cache: dict = {}
"""This process's last material (source, dense reference) and last prepared reference: a
study's tasks come material by material, budget by budget."""


def compute_rows(table: str, task: AcqTask, x64: bool | None = None) -> list[dict]:
    """The rows of one task (pure in the table and the task; a Dask worker adopts the
    submitting process's ``x64``)."""
    from slicejax import pipeline
    from slicejax.io.reference import reference_grid
    from slicejax.io.sources import resolve
    from slicejax.io.tables import placement_for
    from slicejax.slices import Placement
    from slicejax.study.tuning import parse_transform
    from slicejax.transform import TransformSpec

    adopt_x64(x64)
    kind, rel = parse_transform(task.transform)
    spec = TransformSpec(kind, rel if rel is not None else DEFAULT_TRANSFORM_REL)
    if _cache.get("material", (None,))[0] != task.material:
        _cache.clear()  # free the previous material's references first
        src = resolve(task.material)
        _cache["material"] = (task.material, src, reference_grid(src))
    _, src, ref = _cache["material"]
    e_s, a_s, _ = placement_for(task.n, table)
    pl = Placement(e_s, a_s, hv=(task.method == "slices"))
    pkey = (task.material, e_s, a_s, task.method)
    if _cache.get("prepared", (None,))[0] != pkey:
        _cache.pop("prepared", None)
        _cache["prepared"] = (pkey, pipeline.prepare_reference(pl, ref))  # once for all interpolations
    refp = _cache["prepared"][1]
    state = pipeline.simulate(src.brdf, task.n, pl, transform=spec)
    tf = pipeline.value_transform(spec, state)
    rows = []
    for interp in task.interps:
        mre, left = pipeline.grid_mre(pl, state.measured, state.values, refp, interp=interp, transform=tf)
        row = {"material": task.material, "n": task.n, "e_s": e_s, "a_s": a_s, "method": task.method,
               "interp": interp, "mre_percent": float(round(mre, 4)), "left_out": int(left)}
        if task.transform != "none":  # rows of the untransformed method keep their old form
            row["transform"] = task.transform
        rows.append(row)
    return rows


def run_study(args) -> int:
    from slicejax.io.tables import PAPER_TABLE
    from slicejax.study.placement import default_materials
    from slicejax.study.tuning import parse_transform
    from slicejax.transform import TransformSpec

    tnames = []
    for t in args.transforms:
        try:
            kind, rel = parse_transform(t)
            TransformSpec(kind, rel if rel is not None else DEFAULT_TRANSFORM_REL)
        except ValueError as e:
            raise OneLineError(f"--transforms: {e}") from None
        tnames.append(t)
    mats = args.materials or list(default_materials())
    table = args.table or str(PAPER_TABLE)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import jax

    fp = fingerprint({"study": "acquisition", "table": file_digest(table), "x64": bool(jax.config.jax_enable_x64)})
    commit = git_commit()  # the code that computes this run's rows
    store = JournalStore(out / ROWS, lambda rec: rec.get("config") == fp, _row_key,
                         stamp={"config": fp, "commit": commit})
    interps = tuple(args.interp)
    tasks = [AcqTask(name, n, method, t, interps) for name in mats for n in args.n for method in args.methods
             for t in tnames]
    mi = {name: i for i, name in enumerate(mats)}
    t0 = time.perf_counter()

    def lines(task: AcqTask, rows) -> str:
        return "\n".join(f"  [{mi[task.material] + 1}/{len(mats)}] {task.material} n={task.n} {task.method} "
                         f"{task.transform} {r['interp']}: {r['mre_percent']:.3f} % ({time.perf_counter() - t0:.0f} s)"
                         for r in rows)

    runner = executor(getattr(args, "scheduler", None))
    x64 = remote_x64(runner)
    study = Study(name="acquisition", tasks=tasks,
                  compute=functools.partial(compute_rows, table, x64=x64),
                  cells=lambda t: len(t.interps), line=lines, unit="rows",
                  label=lambda t, r: f"{t.material} n={t.n} {t.method} {t.transform}")
    run(study, store, runner)  # the CLI reports a SchedulerError and an interrupt
    by_key = {_row_key(rec): rec for rec in store.records}
    rows = [{k: v for k, v in by_key[key].items() if k not in _STAMP} for t in tasks for key in t.record_keys]
    commits = list(dict.fromkeys(by_key[k]["commit"] for t in tasks for k in t.record_keys))
    write_outputs(out, rows, mats, args, tnames, table, commits)
    return 0


def write_outputs(out: Path, rows: list[dict], mats: list[str], args, tnames: list[str], table: str,
                  commits: list[str]) -> None:
    """``results.csv`` (one line per row) and ``results.md`` (a table per budget, with the
    command and the commits that computed the rows), printed too."""
    import numpy as np

    from slicejax.io.files import atomic_write

    with atomic_write(out / "results.csv", "w", newline="") as f:
        fields = list(rows[0]) + (["transform"] if any("transform" in r for r in rows) else [])
        w = csv.DictWriter(f, fieldnames=list(dict.fromkeys(fields)), restval="none")
        w.writeheader()
        w.writerows(rows)
    cmd = command_line(args)
    lines = [
        "# Adaptive acquisition: MRE on the full grid",
        "",
        f"Produced by `{cmd.strip()}` at commit `{', '.join(commits)}`; placement from `{Path(table).name}`.",
        "MRE in percent over 41 x 41 x 180 x 180 x 3 values; `slices` = this method (axial, diagonal,",
        "horizontal, vertical slices), `ref2` = the paper's Ref. [2] variant (axial and diagonal only).",
        "",
    ]
    keys = [(m, t, i) for m in args.methods for t in tnames for i in args.interp]
    tr = lambda r: r.get("transform", "none")  # noqa: E731
    for n in args.n:
        lines += [f"## n = {n}", "", "| material | " + " | ".join(f"{m} {t} {i}" for m, t, i in keys) + " |",
                  "|---|" + "---|" * len(keys)]
        for name in mats:
            cells = []
            for m, t, i in keys:
                v = [r["mre_percent"] for r in rows if (r["material"], r["n"], r["method"], tr(r), r["interp"]) ==
                     (name, n, m, t, i)]
                cells.append(f"{v[0]:.3f}" if v else "")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        means = []
        for m, t, i in keys:
            v = [r["mre_percent"] for r in rows if (r["n"], r["method"], tr(r), r["interp"]) == (n, m, t, i)]
            means.append(f"**{np.mean(v):.3f}**")
        lines += ["| mean | " + " | ".join(means) + " |", ""]
    with atomic_write(out / "results.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def register(sub) -> None:
    p = sub.add_parser("acquisition", help="MRE of adaptive acquisition per material, budget, method, "
                       "interpolation (full grid)")
    p.add_argument("--materials", nargs="*", help="library names (default: the ten Kurt materials)")
    p.add_argument("--n", type=int, nargs="+", default=[8911, 18721])
    p.add_argument("--methods", nargs="+", choices=("slices", "ref2"), default=["slices", "ref2"])
    p.add_argument("--interp", nargs="+", choices=INTERPOLATIONS, default=list(INTERPOLATIONS))
    p.add_argument("--transforms", nargs="+", metavar="T",
                   default=["none"] + ([f"{DEFAULT_TRANSFORM}:{DEFAULT_TRANSFORM_REL:g}"]
                                       if DEFAULT_TRANSFORM != "none" else []),
                   help="value transforms: none or log:REL (default: none and the default method's)")
    p.add_argument("--table", help="placement table (default: the paper's Table 1)")
    p.add_argument("--out", default="studies/acquisition")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the acquisitions on a dask.distributed cluster (e.g. tcp://host:8786)")
    p.add_argument("--update-checked-in", action="store_true",
                   help="allow rewriting results that git tracks in the output folder (checked-in studies)")
    p.set_defaults(func=run_study)
