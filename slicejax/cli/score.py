"""``slicejax score FILE --reference SRC``: the error of a reconstruction (BRDF.h5) or of a
measurement table (RUN.h5 or a journal, reconstructed by slices as `reconstruct` would)
against a reference, on the full grid or on a seeded subset of its points."""

from __future__ import annotations

import json
import math
import sys
import time

import numpy as np

from slicejax.cli.main import UserError, _add_grid, _grid, run_slices
from slicejax.defaults import INTERPOLATIONS

__all__ = ["register", "cmd_score"]

MAX_SUBSET = 10_000_000


def register(sub) -> None:
    p = sub.add_parser("score", help="MRE and log-RMSE of a BRDF.h5 or a measurement table against a reference")
    p.add_argument("file", metavar="BRDF.h5|RUN.h5", help="a dense reconstruction, a measurement table or a journal")
    p.add_argument("--reference", required=True, metavar="SRC",
                   help="library material name or .toml, measured RGL .bsdf, FIT.h5 or BRDF.h5")
    p.add_argument("--subset", type=int, metavar="N",
                   help="score N seeded random grid points (with a standard error) instead of the whole grid")
    p.add_argument("--seed", type=int, default=2017, help="seed of --subset (default 2017)")
    p.add_argument("--interp", choices=INTERPOLATIONS, help="a table's interpolation along slices (default: its own)")
    p.add_argument("--transform", choices=("none", "log"), help="a table's value transform (default: its own)")
    p.add_argument("--transform-rel", type=float, help="its offset (default: the table's)")
    _add_grid(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_score)


def _kind(path: str) -> str:
    from slicejax.io.fit_file import FitFormatError, input_kind

    try:
        return input_kind(path)
    except FitFormatError as e:
        raise UserError(f"{e} (expected a BRDF.h5, a RUN.h5 or a journal)") from None


def _log_rmse_points(ref: np.ndarray, rec: np.ndarray, theta_i_deg: np.ndarray) -> float:
    from slicejax.metrics import log_rmse_terms_np

    s, n = log_rmse_terms_np(ref, rec, np.cos(np.deg2rad(theta_i_deg)))
    return math.sqrt(s / max(n, 1))


def cmd_score(args) -> int:
    from slicejax.io.sources import SourceError, load_source

    t0 = time.perf_counter()
    args.run = args.file  # run_slices names the table as --run
    kind = _kind(args.file)
    if args.subset is not None and not 2 <= args.subset <= MAX_SUBSET:
        raise UserError(f"--subset {args.subset}: must be between 2 and {MAX_SUBSET:,} points")
    try:
        ref_src = load_source(args.reference)
    except SourceError as e:
        raise UserError(f"--reference {e}") from None
    if kind == "brdf":
        from slicejax.io.runs import read_brdf
        from slicejax.method import BRDFReconstruction
        from slicejax.render.lookup import grid_brdf

        table, grid, _ = read_brdf(args.file)
        rec = BRDFReconstruction(grid_brdf(table, grid))
        what = {"kind": "brdf", "grid": grid.to_dict()}
    else:
        from slicejax.io.runs import read_run

        run = read_run(args.file)
        grid = _grid(args, run.placement.theta_max)
        rec, spec = run_slices(args, run)
        table = None
        what = {"kind": "run", "samples": int(len(run.directions)), "interp": rec.interp, "transform": spec.kind,
                "grid": grid.to_dict()}
    print(f"score {args.file} ({what['kind']}) against {ref_src.name}", file=sys.stderr, flush=True)
    if args.subset is not None:
        from slicejax.brdf import evaluate
        from slicejax.grid import subset_points
        from slicejax.metrics import subset_mre

        if args.subset > grid.size // 3:
            raise UserError(f"--subset {args.subset}: the grid has {grid.size // 3:,} direction pairs")
        dirs = subset_points(grid, args.subset, args.seed)
        ref = np.asarray(evaluate(ref_src.brdf, dirs), np.float64)
        got = np.asarray(rec(dirs), np.float64)
        mre, se = (float(x) for x in subset_mre(ref, got))
        out = {"mre_percent": mre, "se_percent": se, "points": int(args.subset), "seed": args.seed,
               "left_out": int((ref <= 0).sum()), "log_rmse": _log_rmse_points(ref, got, dirs[:, 0])}
    else:
        from slicejax.io.progress import step
        from slicejax.io.reference import reference_grid
        from slicejax.metrics import grid_score

        ref = reference_grid(ref_src, grid)
        with step("  scoring on the grid"):
            s = grid_score(ref, table, grid.theta) if table is not None else rec.score(ref, grid)
        out = {"mre_percent": float(s.mre), "left_out": int(s.left_out), "log_rmse": float(s.log_rmse),
               "values": int(s.n)}
    out = {"file": args.file, "reference": ref_src.name, **what, **out, "seconds": time.perf_counter() - t0}
    if args.json:
        print(json.dumps(out))
    else:
        se = f" ± {out['se_percent']:.3f}" if "se_percent" in out else ""
        where = f"{out['points']:,} points (seed {out['seed']})" if "points" in out else "the full grid"
        print(f"{args.file}: MRE {out['mre_percent']:.3f}{se} %, log-RMSE {out['log_rmse']:.4f} "
              f"against {ref_src.name} on {where}")
    return 0
