"""``python -m slicejax.study COMMAND``: the studies' command line."""

from __future__ import annotations

import argparse
import sys

__all__ = ["main"]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m slicejax.study",
                                 description="slicejax studies and benchmarks")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    p = sub.add_parser("bench", help="performance benchmark, reported as ratios against "
                       "baselines measured in the same run")
    p.add_argument("--material", default="kurt-purple-satin")
    p.add_argument("--n", type=int, default=8911)
    p.add_argument("--repeat", type=int, default=3, help="timed repetitions (best is reported)")
    p.add_argument("--skip-numpy", action="store_true", help="skip the NumPy baseline (c)")
    p.add_argument("--skip-process", action="store_true",
                   help="skip the whole-process measurements (d2, e)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_bench)

    p = sub.add_parser("placement", help="the placement study: err[m, a_s, e_s, n], Table 1 "
                       "(Eq. (3)), Fig. 6, comparison with the paper's Table 1")
    p.add_argument("--config", help="study TOML (default configs/placement.toml)")
    p.add_argument("--quick", action="store_true",
                   help="the quick variant (configs/placement-quick.toml)")
    p.add_argument("--out", help="output folder (default studies/placement/); an existing "
                   "results.h5 there is resumed")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the cells on a dask.distributed cluster (e.g. tcp://host:8786)")
    p.add_argument("--restart", action="store_true", help="discard an existing results.h5")
    p.add_argument("--extrapolate", metavar="CONFIG",
                   help="protocol whose cost cost.md extrapolates from this run's timings "
                   "(default configs/placement.toml; 'none' to skip)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_placement)

    p = sub.add_parser("stability", help="leave-one-out optimum (Fig. 17) and Table 3 from a "
                       "finished placement study")
    p.add_argument("--from", dest="from_dir", required=True, metavar="DIR",
                   help="folder holding the placement study's results.h5")
    p.add_argument("--out", help="output folder (default: the --from folder)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_stability)

    p = sub.add_parser("compare", help="adaptive slices vs uniform sampling with barycentric and RBF "
                       "interpolation: Table 2, Figs. 8-10, summary.json")
    p.add_argument("--config", help="study TOML (default configs/compare.toml)")
    p.add_argument("--out", help="output folder (default studies/compare/); finished cells there "
                   "are reused")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_compare)

    from slicejax.study.acquisition import register as register_acquisition

    register_acquisition(sub)
    return ap


def _bench(args) -> int:
    from slicejax.study.bench import run_bench

    return run_bench(args)


def _placement(args) -> int:
    from slicejax.study.report import cmd_placement

    return cmd_placement(args)


def _stability(args) -> int:
    from slicejax.study.report import cmd_stability

    return cmd_stability(args)


def _compare(args) -> int:
    from slicejax.study.compare import cmd_compare

    return cmd_compare(args)


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = ap.parse_args(argv)
    args.argv = argv
    if not getattr(args, "command", None):
        ap.print_help(sys.stderr)
        return 2
    from slicejax.cli import _setup_jax, _user_errors

    _setup_jax()
    try:
        return int(args.func(args) or 0)
    except _user_errors() as e:  # StudyConfigError is a OneLineError
        print(f"slicejax.study {args.command}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
