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
    return ap


def _bench(args) -> int:
    from slicejax.study.bench import run_bench

    return run_bench(args)


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not getattr(args, "command", None):
        ap.print_help(sys.stderr)
        return 2
    from slicejax.cli import _setup_jax, _user_errors

    _setup_jax()
    try:
        return int(args.func(args) or 0)
    except _user_errors() as e:
        print(f"slicejax.study {args.command}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
