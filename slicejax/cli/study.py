"""``python -m slicejax.study COMMAND``: the studies' command line."""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

from slicejax.errors import UsageError

__all__ = ["main"]

MAX_REPEAT = 100  # timed repetitions of the benchmark
MAX_BUDGET = 2**31 - 1  # the sampler counts samples in int32


def build_parser() -> argparse.ArgumentParser:
    from slicejax.cli import OneLineParser

    ap = OneLineParser(prog="python -m slicejax.study",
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
    p.add_argument("--out", help="output folder (default studies/placement/, with --quick "
                   "studies/placement-quick/); an existing results.h5 there is resumed")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the cells on a dask.distributed cluster (e.g. tcp://host:8786)")
    p.add_argument("--restart", action="store_true", help="discard an existing results.h5")
    p.add_argument("--extrapolate", metavar="CONFIG",
                   help="protocol whose cost cost.md extrapolates from this run's timings "
                   "(default configs/placement.toml; 'none' to skip)")
    p.add_argument("--report-only", action="store_true",
                   help="write the tables, figures and cost.md from results.h5 in --out, computing no cell "
                   "(an unfinished study: its finished budgets)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--json", action="store_true")
    p.add_argument("--update-checked-in", action="store_true", help=CHECKED_IN_HELP)
    p.set_defaults(func=_placement)

    p = sub.add_parser("stability", help="leave-one-out optimum (Fig. 17) and Table 3 from a "
                       "finished placement study")
    p.add_argument("--from", dest="from_dir", required=True, metavar="DIR",
                   help="folder holding the placement study's results.h5")
    p.add_argument("--out", help="output folder (default: the --from folder)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--update-checked-in", action="store_true", help=CHECKED_IN_HELP)
    p.set_defaults(func=_stability)

    p = sub.add_parser("compare", help="adaptive slices vs uniform sampling with barycentric and RBF "
                       "interpolation: Table 2, Figs. 8-10, summary.json")
    p.add_argument("--config", help="study TOML (default configs/compare.toml)")
    p.add_argument("--out", help="output folder (default studies/compare/); finished cells there "
                   "are reused")
    p.add_argument("--report-only", action="store_true",
                   help="rewrite the tables, figures and summary from the cells already in --out, computing none")
    p.add_argument("--renders-only", action="store_true",
                   help="draw Fig. 10 for the render materials (with their tuned settings), computing no cell")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--json", action="store_true")
    p.add_argument("--update-checked-in", action="store_true", help=CHECKED_IN_HELP)
    p.set_defaults(func=_compare)

    from slicejax.study.acquisition import register as register_acquisition

    register_acquisition(sub)
    from slicejax.study.sensitivity import register as register_sensitivity

    register_sensitivity(sub)
    from slicejax.study.optimise import register as register_optimise

    register_optimise(sub)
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


class _ArgError(UsageError):
    """A study argument that is bad before any work (one line, exit status 2)."""


def _check_toml(path, name: str) -> None:
    """A configuration file that exists, is UTF-8 and parses as TOML (the study's own loader
    then checks its keys); one line naming the file otherwise."""
    from slicejax.io.files import read_input_text

    text = read_input_text(path, "a TOML file", name, error=_ArgError)
    try:
        tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise _ArgError(f"{path}: invalid TOML: {e}") from None


def _check_args(args) -> None:
    """Arguments checked before any study starts: configuration files, output folders
    (never an input), budgets and counts."""
    from slicejax.io.files import check_output

    inputs = []
    for name in ("config", "extrapolate", "table"):
        v = getattr(args, name, None)
        if v and not (name == "extrapolate" and v in ("none", "")):
            if name != "table":
                _check_toml(v, f"--{name}")
            inputs.append(v)
    if args.command == "stability":
        src = Path(args.from_dir)
        if not src.is_dir():
            raise _ArgError(f"--from {args.from_dir}: not a directory (the placement study's output folder)")
    if getattr(args, "out", None) is not None:
        check_output(args.out, inputs, "--out", folder=True)
    if hasattr(args, "update_checked_in") and not args.update_checked_in:
        from slicejax.study.checked_in import refuse_checked_in

        out, what = _output_folder(args)
        msg = refuse_checked_in(out, what)
        if msg:
            raise _ArgError(msg)
    if getattr(args, "scheduler", None):
        from slicejax.study.framework import executor

        executor(args.scheduler)  # dask.distributed is there (connecting waits for the study)
    if args.command in ("bench", "acquisition"):
        ns = args.n if isinstance(args.n, list) else [args.n]
        for n in ns:
            if not 1 <= n <= MAX_BUDGET:
                raise _ArgError(f"--n {n}: the budget must be a number of samples in 1..{MAX_BUDGET}")
    if args.command == "bench" and not 1 <= args.repeat <= MAX_REPEAT:
        raise _ArgError(f"--repeat {args.repeat}: must be in 1..{MAX_REPEAT}")
    if args.command == "acquisition":  # before the first material's reference is tabulated
        from slicejax.io.tables import load_table

        if args.table:
            load_table(args.table)
    if args.command in ("bench", "acquisition"):
        from slicejax.cli.main import source

        option = "--materials" if getattr(args, "materials", None) else "--material"
        for name in getattr(args, "materials", None) or [getattr(args, "material", None)]:
            if name is not None:
                source(material=name, option=option)


def _output_folder(args) -> tuple[Path, str]:
    """The folder a study command writes, and the option (or default) that chose it."""
    if getattr(args, "out", None) is not None:
        return Path(args.out), "--out"
    if args.command == "stability":
        return Path(args.from_dir), "--from (the default --out)"
    if args.command == "optimise":
        from slicejax.study.optimise import output_folder

        return output_folder(args), "the default output folder"
    if args.command == "compare":
        from slicejax.study.compare import DEFAULT_OUT
    else:
        from slicejax.study.placement import DEFAULT_OUT, QUICK_OUT

        if getattr(args, "quick", False):
            DEFAULT_OUT = QUICK_OUT
    return Path(DEFAULT_OUT), "the default output folder"


CHECKED_IN_HELP = "allow rewriting results that git tracks in the output folder (checked-in studies)"


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = ap.parse_args(argv)
    args.argv = argv
    if not getattr(args, "command", None):
        ap.print_help(sys.stderr)
        return 2
    from slicejax.cli import _setup_jax, _user_errors, error_line
    from slicejax.study.framework import SchedulerError

    try:
        _check_args(args)
        _setup_jax()
        return int(args.func(args) or 0)
    except SchedulerError as e:
        print(error_line(f"slicejax.study {args.command}", f"--scheduler {e}"), file=sys.stderr)
        return 2
    except (_ArgError, *_user_errors()) as e:
        print(error_line(f"slicejax.study {args.command}", e), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\n{_interrupted(args)}", file=sys.stderr)
        return 130


def _interrupted(args) -> str:
    """The line an interrupted study prints: where its finished work is kept, and how to resume."""
    from slicejax.study import acquisition, compare, optimise, placement

    kept = {"acquisition": (acquisition.ROWS, "row"), "compare": (compare.CELLS, "cell"),
            "optimise": (optimise.CELLS, "cell"), "placement": (placement.RESULTS, "cell")}
    if args.command not in kept:
        return f"{args.command}: interrupted"
    name, unit = kept[args.command]
    out = _output_folder(args)[0]
    line = f"{args.command}: interrupted; {out / name} holds every finished {unit} — rerun the same command to resume"
    if args.command == "placement":
        line += ", or add --report-only for the finished budgets' tables"
    return line
