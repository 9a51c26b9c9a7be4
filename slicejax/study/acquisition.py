"""``python -m slicejax.study acquisition``: MRE of adaptive acquisition + reconstruction per
material, budget, method (slices with horizontal/vertical slices, or the paper's Ref. [2]
variant), value transform and interpolation along slices, on the full evaluation grid. The placement for each
budget comes from the paper's Table 1 (the study's own table when ``--table`` names it).

Writes ``results.csv`` and ``results.md`` (with the command and commit that produced them)
to ``--out`` (default ``studies/acquisition/``).
"""

from __future__ import annotations

import csv
import sys
import time
from pathlib import Path

from slicejax.defaults import DEFAULT_TRANSFORM, DEFAULT_TRANSFORM_REL, INTERPOLATIONS
from slicejax.errors import OneLineError

__all__ = ["register", "run"]


def run(args) -> int:
    import numpy as np

    from slicejax import pipeline
    from slicejax.io.reference import reference_grid
    from slicejax.io.sources import resolve
    from slicejax.io.tables import PAPER_TABLE, placement_for
    from slicejax.slices import Placement
    from slicejax.study.placement import default_materials, git_commit
    from slicejax.study.report import command_line
    from slicejax.study.tuning import parse_transform
    from slicejax.transform import TransformSpec

    specs = []
    for t in args.transforms:
        try:
            kind, rel = parse_transform(t)
        except ValueError as e:
            raise OneLineError(f"--transforms: {e}") from None
        specs.append((t, TransformSpec(kind, rel if rel is not None else DEFAULT_TRANSFORM_REL)))
    mats = args.materials or list(default_materials())
    table = args.table or str(PAPER_TABLE)
    commit = git_commit()  # the code that computes the rows
    rows = []
    t0 = time.perf_counter()
    for mi, name in enumerate(mats):
        src = resolve(name)
        ref = reference_grid(src)
        for n in args.n:
            e_s, a_s, _ = placement_for(n, table)
            for method in args.methods:
                pl = Placement(e_s, a_s, hv=(method == "slices"))
                refp = pipeline.prepare_reference(pl, ref)  # once for all interpolations
                for tname, spec in specs:
                    state = pipeline.simulate(src.brdf, n, pl, transform=spec)
                    tf = pipeline.value_transform(spec, state)
                    for interp in args.interp:
                        mre, left = pipeline.grid_mre(pl, state.measured, state.values, refp, interp=interp,
                                                      transform=tf)
                        row = {"material": name, "n": n, "e_s": e_s, "a_s": a_s, "method": method,
                               "interp": interp, "mre_percent": round(mre, 4), "left_out": left}
                        if tname != "none":  # rows of the untransformed method keep their old form
                            row["transform"] = tname
                        rows.append(row)
                        print(f"  [{mi + 1}/{len(mats)}] {name} n={n} {method} {tname} {interp}: {mre:.3f} % "
                              f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "results.csv", "w", newline="") as f:
        fields = list(rows[0]) + (["transform"] if any("transform" in r for r in rows) else [])
        w = csv.DictWriter(f, fieldnames=list(dict.fromkeys(fields)), restval="none")
        w.writeheader()
        w.writerows(rows)
    cmd = command_line(args)
    lines = [
        "# Adaptive acquisition: MRE on the full grid",
        "",
        f"Produced by `{cmd.strip()}` at commit `{commit}`; placement from `{Path(table).name}`.",
        "MRE in percent over 41 x 41 x 180 x 180 x 3 values; `slices` = this method (axial, diagonal,",
        "horizontal, vertical slices), `ref2` = the paper's Ref. [2] variant (axial and diagonal only).",
        "",
    ]
    keys = [(m, t, i) for m in args.methods for t, _ in specs for i in args.interp]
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
    (out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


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
    p.add_argument("--update-checked-in", action="store_true",
                   help="allow rewriting results that git tracks in the output folder (checked-in studies)")
    p.set_defaults(func=run)
