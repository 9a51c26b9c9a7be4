"""``slicejax baseline``: uniform sampling with barycentric or RBF interpolation, and its MRE.

    slicejax baseline --method barycentric|rbf (--scheme K | --n N) (--material NAME | --bsdf FILE)
                      [--kernel K --shape S --transform T] [--theta-step D --phi-step D] [--json]

Samples the material at every reciprocal pair of the scheme's directions (a simulated
measurement), interpolates, and reports the MRE against the reference tabulation on the
evaluation grid (the full 2-degree grid unless --theta-step/--phi-step say otherwise).
"""

from __future__ import annotations

import sys
import time

__all__ = ["register", "cmd_baseline"]

METHODS = ("barycentric", "rbf")


def register(subparsers) -> None:
    """Add the ``baseline`` command to the ``slicejax`` parser."""
    from slicejax.baselines import (
        RBF_DEFAULT_KERNEL,
        RBF_DEFAULT_SHAPE,
        RBF_DEFAULT_TRANSFORM,
        RBF_KERNELS,
        RBF_TRANSFORMS,
    )

    p = subparsers.add_parser(
        "baseline", help="uniform sampling + barycentric or RBF interpolation, MRE on the full grid")
    # --method and --kernel are checked in cmd_baseline, not by argparse choices, so that a
    # bad value gives the one-line error every command promises.
    p.add_argument("--method", required=True, help="barycentric or rbf")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--scheme", type=int, help="scheme number 1..30")
    g.add_argument("--n", type=int, help="sample budget: the scheme with the nearest count is used")
    s = p.add_mutually_exclusive_group(required=True)
    s.add_argument("--material", help="library material name (see `slicejax materials`) or a .toml")
    s.add_argument("--bsdf", help="measured RGL .bsdf file")
    p.add_argument("--kernel", default=RBF_DEFAULT_KERNEL,
                   help=f"RBF kernel: {', '.join(RBF_KERNELS)} (default {RBF_DEFAULT_KERNEL})")
    p.add_argument("--shape", type=float, default=RBF_DEFAULT_SHAPE,
                   help=f"RBF shape: eps = SHAPE / mean nearest-neighbour chordal spacing "
                        f"(default {RBF_DEFAULT_SHAPE:g})")
    p.add_argument("--transform", default=RBF_DEFAULT_TRANSFORM,
                   help=f"what the RBF interpolates: {', '.join(RBF_TRANSFORMS)} (log: log(f + delta); "
                        f"default {RBF_DEFAULT_TRANSFORM})")
    p.add_argument("--theta-step", type=float, default=2.0,
                   help="evaluation grid step in theta, degrees (default 2: the paper's grid)")
    p.add_argument("--phi-step", type=float, default=2.0,
                   help="evaluation grid step in phi, degrees (default 2)")
    p.add_argument("--out", metavar="BRDF.h5", help="also write the dense reconstruction (BRDF.h5)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_baseline)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def cmd_baseline(args) -> int:
    """Run the baseline; returns the exit status."""
    import json

    from slicejax.baselines import rbf
    from slicejax.baselines.schemes import N_SCHEMES, THETA_MAX, nearest_scheme, scheme, scheme_sizes
    from slicejax.cli import UserError, source
    from slicejax.grid import Grid
    from slicejax.io.reference import reference_grid
    from slicejax.methods import build_method

    t0 = time.perf_counter()
    if args.method not in METHODS:
        raise UserError(f"--method {args.method!r}: choose one of {', '.join(METHODS)}")
    if args.method == "rbf":
        if args.kernel not in rbf.KERNELS:
            raise UserError(f"--kernel {args.kernel!r}: choose one of {', '.join(rbf.KERNELS)}")
        if args.transform not in rbf.TRANSFORMS:
            raise UserError(f"--transform {args.transform!r}: choose one of {', '.join(rbf.TRANSFORMS)}")
        if not 0 < args.shape < float("inf"):
            raise UserError(f"--shape {args.shape:g}: must be a finite number > 0")
    if args.scheme is not None:
        if not 1 <= args.scheme <= N_SCHEMES:
            raise UserError(f"--scheme {args.scheme}: schemes are numbered 1..{N_SCHEMES}")
        k = args.scheme
    else:
        if args.n <= 0:
            raise UserError(f"--n {args.n}: the budget must be a positive number of samples")
        H = scheme_sizes()[-1]
        largest = H * (H + 1) // 2
        if args.n > largest:
            raise UserError(f"--n {args.n}: more than the {largest} samples of the largest uniform "
                            f"scheme ({N_SCHEMES})")
        k = nearest_scheme(args.n)
    try:
        grid = Grid(args.theta_step, args.phi_step, THETA_MAX)
    except ValueError as e:
        raise UserError(str(e)) from None
    src = source(args.material, args.bsdf)
    if args.out is not None:
        from slicejax.io.files import check_output

        check_output(args.out, [p for p in (args.material, args.bsdf) if p], "--out")
    sc = scheme(k)
    _log(f"baseline {args.method} {src.name}: scheme {k} (H={sc.H}, n={sc.n})"
         + (f" for --n {args.n}" if args.n is not None else ""))
    ref = reference_grid(src, grid)
    t1 = time.perf_counter()
    options = {} if args.method == "barycentric" else {"kernel": args.kernel, "shape": args.shape,
                                                       "transform": args.transform}
    try:
        model = build_method(args.method, src.brdf, sc.n, scheme=k, **options)
    except ValueError as e:
        raise UserError(f"--shape {args.shape:g}: {e}") from None
    extra = {} if args.method == "barycentric" else {
        "kernel": model.kernel, "shape": args.shape, "transform": model.transform, "eps": model.eps,
        "cond": model.cond}
    if args.out is None:
        score = model.score(ref, grid, mre_only=True)  # streamed: never holds the dense grid
    else:
        from slicejax.io.runs import command_line, file_ref, write_brdf
        from slicejax.metrics import grid_score

        dense = model.on_grid(grid)
        score = grid_score(ref, dense, grid.theta, mre_only=True)
        attrs = {"method": args.method, "scheme": k, "n": sc.n, "source": src.name, "command": command_line(),
                 **options}
        if src.path:
            r = file_ref(src.path, args.out, src.fingerprint)
            attrs.update(source_path=r["path"], source_sha256=r["sha256"])
        write_brdf(args.out, dense, grid, attrs)
        _log(f"  wrote {args.out}")
    mre, left_out = score.mre, score.left_out
    t2 = time.perf_counter()
    out = {"method": args.method, "material": src.name, "scheme": k, "H": sc.H, "n": sc.n,
           **({"n_requested": args.n} if args.n is not None else {}), **extra,
           "grid": grid.to_dict(), "mre_percent": mre, "left_out": left_out,
           "interp_seconds": t2 - t1, "seconds": t2 - t0, **({"out": str(args.out)} if args.out else {})}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{src.name}: {args.method}, scheme {k} (H={sc.H}, n={sc.n}), MRE {mre:.3f} %"
              + (f" ({left_out} points with reference <= 0 left out)" if left_out else "")
              + f", {out['seconds']:.1f} s (interpolation and MRE {out['interp_seconds']:.1f} s)")
    return 0
