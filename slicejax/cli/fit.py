"""`slicejax fit`: fit Kurt / Ward models to a measurement table, a dense BRDF or a measured
file, optionally with an emcee posterior, and write FIT.h5 (usable as `--material FIT.h5`).

Where the data come from:

* RUN.h5 (a sparse measurement table): every sample is fitted (it is what was measured);
  tables larger than `--points` are subsampled (seeded) to keep the fit fast.
* BRDF.h5 (dense grid) and `--bsdf FILE` / `--material NAME` (continuous): `--points`
  (default 4096) seeded direction pairs, 3/4 uniform over θ ≤ θmax and 1/4 near the mirror
  direction (`slicejax.fit._points`); the MRE is also reported on `--holdout` (default 4096)
  seeded random nodes of the evaluation grid (the dense file's grid, else the paper's
  2° grid), an estimate of the grid MRE (docs/decisions.md decision 5) with its standard error.

The seeded starts run `--agree` K at a time (default 3) and stop once K of them agree on the
best loss (0: all starts at once); each start's loss, steps and termination reason go to
stderr, and FIT.h5 records `starts_run` and `starts_agreeing`.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

__all__ = ["register", "cmd_fit"]


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def register(subparsers) -> None:
    """Add the `fit` command to the CLI's subparsers."""
    from slicejax.defaults import FIT_MODELS

    p = subparsers.add_parser(
        "fit", help="fit a Kurt / Ward model (Levenberg-Marquardt; optional emcee posterior)",
        description="Fit an analytic BRDF model to a measurement table (RUN.h5), a dense BRDF "
        "(BRDF.h5), a measured file (--bsdf) or a library material (--material).",
    )
    p.add_argument("input", nargs="?", metavar="RUN.h5|BRDF.h5", help="measurement table or dense BRDF")
    p.add_argument("--bsdf", help="measured RGL .bsdf file")
    p.add_argument("--material", help="library material (or .toml / FIT.h5) to fit, e.g. to compare models")
    # no argparse `choices`: its error is a usage block, and bad input gets one line here
    p.add_argument("--model", required=True, help=f"model to fit: {', '.join(FIT_MODELS)}")
    p.add_argument("--lobes", type=int, default=1, help="Kurt lobes (default 1)")
    p.add_argument("--shared-shape", action="store_true",
                   help="one lobe shape (roughness, alpha) for all channels; weights stay per channel")
    p.add_argument("--free-gamma", action="store_true", help="fit the orientation gamma")
    p.add_argument("--gamma", type=float, default=0.0, dest="gamma_deg",
                   help="orientation, degrees (default 0): fixed, or with --free-gamma the first start's")
    p.add_argument("--points", type=int, default=4096,
                   help="direction pairs fitted: drawn from a dense or measured source; a larger RUN.h5 "
                   "table is subsampled to this many (default 4096)")
    p.add_argument("--holdout", type=int, default=4096,
                   help="held-out random grid nodes for the MRE of dense/measured sources (default 4096; 0: none)")
    p.add_argument("--starts", type=int, default=8, help="seeded starts (default 8)")
    p.add_argument("--seed", type=int, default=0, help="seed of subsampling, starts and MCMC (default 0)")
    p.add_argument("--max-steps", type=int, default=400, help="Levenberg-Marquardt step cap (default 400)")
    p.add_argument("--agree", type=int, default=3, metavar="K",
                   help="stop once K starts agree on the best loss (relative 1e-4; starts run K at a time; "
                   "default 3; 0: run all starts)")
    p.add_argument("--mcmc", action="store_true", help="also sample the posterior with emcee")
    p.add_argument("--walkers", type=int, default=None, help="emcee walkers (default max(32, 2P+2))")
    p.add_argument("--steps", type=int, default=2000, help="emcee steps (default 2000)")
    p.add_argument("--burn", type=int, default=None, help="steps discarded (default steps/2)")
    p.add_argument("--corner", metavar="PNG", help="corner plot of the posterior (default with --out: "
                   "FIT.corner.png)")
    p.add_argument("--out", metavar="FIT.h5", help="write the fit (and FIT.chains.h5 with --mcmc)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_fit)


# Upper bounds of the counts: beyond them a fit takes hours or more memory than a machine has.
MAX_POINTS = 1 << 24
MAX_LOBES = 8
MAX_STARTS = 1000
MAX_LM_STEPS = 100_000
MAX_MCMC_STEPS = 1_000_000
MAX_WALKERS = 10_000


def _positive(name: str, v: int, zero_ok: bool = False, most: int | None = None) -> int:
    from slicejax.cli import UserError

    if v < 0 or (v == 0 and not zero_ok):
        raise UserError(f"{name} {v} must be {'>= 0' if zero_ok else 'a positive integer'}")
    if most is not None and v > most:
        raise UserError(f"{name} {v} must be at most {most}")
    return v


def _check_outputs(args) -> None:
    """--out, its chains file and --corner: writable and none of them an input."""
    from slicejax.cli import UserError
    from slicejax.io import fit_file as fio
    from slicejax.io.files import check_output, same_file

    inputs = (args.input, args.bsdf, args.material)
    if args.out is not None:
        if not str(args.out).endswith(".h5"):
            raise UserError(f"--out {args.out}: a fit is written as an .h5 file")
        check_output(args.out, inputs, "--out")
        if args.mcmc:
            check_output(fio.chains_path(args.out), inputs, "--out (its chains file)")
    if args.corner is not None:
        check_output(args.corner, inputs, "--corner")
        if args.out and same_file(args.corner, args.out):
            raise UserError(f"--corner {args.corner}: is also --out")


def _load_samples(args):
    """(dirs_deg, values, source info, holdout (dirs, values) or None)."""
    from slicejax.brdf import evaluate
    from slicejax.cli import UserError
    from slicejax.fit import _points
    from slicejax.grid import FULL_GRID
    from slicejax.io import fit_file as fio

    given = [x is not None for x in (args.input, args.bsdf, args.material)]
    if sum(given) != 1:
        raise UserError("give exactly one of RUN.h5 / BRDF.h5, --bsdf FILE or --material NAME")
    rng_seed = args.seed
    if args.input is not None:
        try:
            kind = fio.input_kind(args.input)
        except fio.FitFormatError as e:
            raise UserError(str(e)) from None
        if kind == "run":
            from slicejax.io.runs import read_run

            run = read_run(args.input)
            d, v = run.directions, run.values
            if len(d) > args.points:
                keep = np.sort(np.random.default_rng(rng_seed).choice(len(d), args.points, replace=False))
                _log(f"  {len(d)} samples; fitting a seeded subset of {args.points} (--points)")
                d, v = d[keep], v[keep]
            return d, v, {"kind": "run", "path": str(args.input), "name": str(run.attrs.get("source", ""))}, None
        from slicejax.io.runs import brdf_grid

        brdf_grid(args.input)  # attributes and /brdf shape, one line naming the file
        try:
            grid = fio.dense_grid(args.input)
        except fio.FitFormatError as e:
            raise UserError(str(e)) from None
        idx = _points.grid_points(grid, args.points, seed=rng_seed)
        d = _points.grid_directions(grid, idx)
        v = _checked(args.input, idx, fio.read_grid_points(args.input, idx))
        hold = None
        if args.holdout:
            hidx = _points.grid_points(grid, args.holdout, seed=rng_seed + 1, specular_fraction=0.0)
            hold = (_points.grid_directions(grid, hidx), _checked(args.input, hidx,
                                                                 fio.read_grid_points(args.input, hidx)))
        return d, v, {"kind": "brdf", "path": str(args.input), "grid": grid.to_dict()}, hold
    from slicejax.cli.main import source

    src = source(material=args.material, bsdf=args.bsdf)
    d = _points.continuous_points(args.points, seed=rng_seed)
    v = evaluate(src.brdf, d).astype(np.float64)
    hold = None
    if args.holdout:
        # random nodes of the paper's evaluation grid: the held-out MRE estimates the grid MRE
        hidx = _points.grid_points(FULL_GRID, args.holdout, seed=rng_seed + 1, specular_fraction=0.0)
        hd = _points.grid_directions(FULL_GRID, hidx)
        hold = (hd, evaluate(src.brdf, hd).astype(np.float64))
    return d, v, {"kind": src.kind, "path": src.path, "name": src.name, "fingerprint": src.fingerprint}, hold


def _checked(path, idx, v):
    """The values read at grid nodes: a NaN / inf / negative one is an error naming the file
    and the node (the dense file is not read whole, only where the fit looks)."""
    from slicejax.cli import UserError

    bad = ~np.isfinite(v) | (v < 0)
    if bad.any():
        r, c = (int(x) for x in np.argwhere(bad)[0])
        raise UserError(f"{path}: /brdf{[int(x) for x in idx[r]] + [c]} = {float(v[r, c])!r} is "
                        f"non-finite or negative")
    return v


def _holdout_mre(brdf, hold) -> dict:
    """MRE on held-out points with its standard error over direction pairs (their three
    channels are correlated; docs/decisions.md decision 5), percent
    (:func:`slicejax.metrics.point_mre_np`)."""
    from slicejax.brdf import evaluate
    from slicejax.metrics import point_mre_np

    d, ref = hold
    score = point_mre_np(ref, evaluate(brdf, d).astype(np.float64))
    return {"mre_holdout_percent": score.mre, "mre_holdout_stderr": score.se,
            "holdout_points": int(len(d)), "holdout_left_out": score.left_out}


def cmd_fit(args) -> int:
    """Run `slicejax fit` (see the module docstring); returns the exit status."""
    import jax

    # LM's normal equations square the condition number: float32 would limit the fitted
    # parameters to ~1e-3 relative on ill-conditioned Kurt fits (see slicejax.fit._fit).
    jax.config.update("jax_enable_x64", True)

    from slicejax.cli import UserError
    from slicejax.fit import FitInputError, fit, layout_for, prepare_data
    from slicejax.io.progress import progress, step

    t0 = time.perf_counter()
    if args.lobes > MAX_LOBES:
        raise UserError(f"--lobes {args.lobes} must be at most {MAX_LOBES}")
    if not np.isfinite(args.gamma_deg):
        raise UserError(f"--gamma {args.gamma_deg:g}: must be a finite number of degrees")
    try:  # options first: a bad --model fails before any file is read
        layout_for(args.model, args.lobes, args.shared_shape, args.free_gamma, args.gamma_deg)
    except FitInputError as e:
        raise UserError(str(e)) from None
    _positive("--points", args.points, most=MAX_POINTS)
    _positive("--holdout", args.holdout, zero_ok=True, most=MAX_POINTS)
    _positive("--starts", args.starts, most=MAX_STARTS)
    _positive("--max-steps", args.max_steps, most=MAX_LM_STEPS)
    _positive("--agree", args.agree, zero_ok=True, most=MAX_STARTS)
    _positive("--seed", args.seed, zero_ok=True, most=2**32 - 2)
    if args.mcmc:
        _positive("--steps", args.steps, most=MAX_MCMC_STEPS)
        if args.walkers is not None:
            _positive("--walkers", args.walkers, most=MAX_WALKERS)
        if args.burn is not None and not 0 <= args.burn < args.steps:
            raise UserError(f"--burn {args.burn} must be in [0, --steps {args.steps})")
    elif args.corner:
        raise UserError("--corner needs --mcmc")
    _check_outputs(args)
    d, v, source, hold = _load_samples(args)
    where = source.get("path") or "input"
    try:  # validate before the progress line, so bad data give exactly one line on stderr
        prepare_data(d, v)
    except FitInputError as e:
        raise UserError(f"{where}: {e}") from None
    _log(f"fit {args.model} to {source['kind']} {source.get('path')}: {len(d)} direction pairs, "
         f"{args.starts} starts")
    try:
        with progress("fit", args.starts, unit="starts") as bar:
            res = fit(d, v, args.model, lobes=args.lobes, shared_shape=args.shared_shape,
                      free_gamma=args.free_gamma, gamma_deg=args.gamma_deg, starts=args.starts, seed=args.seed,
                      max_steps=args.max_steps, agree=args.agree, progress=_fit_progress(bar, args))
    except FitInputError as e:
        raise UserError(f"{where}: {e}") from None
    t_fit = time.perf_counter() - t0
    _log(f"  MRE {res.mre_percent:.2f} % on the fitted points, {res.iterations} LM steps, "
         f"{describe_termination(res.termination, res.iterations)} ({t_fit:.1f} s)")
    out = res.to_dict()
    out["source"] = source
    extra = {}
    if hold is not None:
        extra = _holdout_mre(res.brdf, hold)
        out.update(extra)
        _log(f"  MRE {extra['mre_holdout_percent']:.2f} ± {extra['mre_holdout_stderr']:.2f} % on "
             f"{extra['holdout_points']} held-out grid nodes")
    out["seconds_fit"] = t_fit

    post = None
    if args.mcmc:
        from slicejax.fit.mcmc import sample_posterior

        burn = args.burn
        if burn is not None and not 0 <= burn < args.steps:
            raise UserError(f"--burn {burn} must be in [0, --steps {args.steps})")
        if args.walkers is not None and args.walkers < 2 * res.layout.size:
            raise UserError(f"--walkers {args.walkers} must be >= 2 x {res.layout.size} parameters")
        with progress("  emcee", args.steps, unit="steps") as bar:
            post = sample_posterior(res, prepare_data(d, v), nwalkers=args.walkers, nsteps=args.steps, burn=burn,
                                    seed=args.seed, progress=bar.callback)
        out["posterior"] = post.to_dict()
        _log(f"  emcee: acceptance {post.acceptance:.2f}, max autocorrelation time "
             f"{np.nanmax(post.autocorr):.0f} steps")

    from slicejax.io.runs import command_line

    attrs = {"starts_run": res.starts_run, "starts_agreeing": res.starts_agreeing, "agree": args.agree,
             "source": source, "command": command_line(), **extra}
    if args.out:
        from slicejax.io import fit_file as fio

        fio.write_fit(args.out, res, d, v, attrs, posterior=post)
        out["out"] = str(args.out)
        if post is not None:
            cp = fio.write_chains(fio.chains_path(args.out), post)
            out["chains"] = str(cp)
    corner = args.corner
    if corner is None and post is not None and args.out:
        from slicejax.io import fit_file as fio

        corner = str(fio.chains_path(args.out)).replace(".chains.h5", ".corner.png")
    if corner and post is not None:
        from slicejax.plotting import corner_figure

        with step(f"  corner plot of {len(post.names)} parameters"):
            fig_c = corner_figure(post.samples, post.names, truths=res.x)
            fig_c.savefig(corner, dpi=fig_c.dpi)
        out["corner"] = corner
    out["seconds"] = time.perf_counter() - t0

    text = (f"{args.model} fit to {source.get('path')}: MRE {res.mre_percent:.2f} % (fitted points)"
            + (f", {out['mre_holdout_percent']:.2f} % (held out)" if "mre_holdout_percent" in out else "")
            + f", {describe_termination(res.termination, res.iterations)}"
            + (f", stopped after {res.starts_run} of {args.starts} starts ({res.starts_agreeing} agree)"
               if res.stopped_early else "")
            + f", {out['seconds']:.1f} s"
            + (f"\nwrote {args.out}" if args.out else ""))
    print(json.dumps(_jsonable(out)) if args.json else text)
    return 0


_TERMINATION = {
    "tolerance": "converged by tolerance",
    "loss_stalled": "converged (loss stalled)",
    "max_steps": "step cap reached",
    "non_finite": "non-finite loss",
    "unfinished": "unfinished (the best start converged first)",
}


def describe_termination(reason: str, steps: int) -> str:
    """Why a start stopped, in words ("converged by tolerance", "step cap reached (400 steps)")."""
    text = _TERMINATION.get(reason, reason)
    return f"{text} ({steps} steps)" if reason == "max_steps" else text


def _fit_progress(bar, args):
    """The fit's progress callback: the bar counts finished starts, a round sets its note,
    each start gets a line of its own."""
    from slicejax.fit._fit import AGREE_RTOL

    state = {"done": 0}

    def on(ev: dict) -> None:
        if ev["event"] == "round":
            starts = (f"start {ev['first']}" if ev["last"] - ev["first"] == 1
                      else f"starts {ev['first']}-{ev['last'] - 1}")
            bar.note(f"{starts}: step {ev['steps']}/{ev['max_steps']}, best loss {ev['best_loss']:.6g}")
        elif ev["event"] == "start":
            state["done"] += 1
            bar.write(f"  start {ev['index']}: loss {ev['loss']:.6g}, {ev['steps']} steps, "
                      f"{describe_termination(ev['termination'], ev['steps'])}")
            bar.note("")
            bar.set(state["done"])
        elif ev["event"] == "done" and ev["stopped_early"]:
            bar.write(f"  {ev['starts_agreeing']} starts agree on the best loss (relative {AGREE_RTOL:g}): "
                      f"stopped after {ev['starts_run']} of {ev['starts']} starts (--agree {args.agree}; "
                      "0 runs all)")
            bar.set(ev["starts_run"], ev["starts_run"])

    return on


def _jsonable(obj):
    """Strict JSON: non-finite floats (an undetermined parameter's stderr) become null."""
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer | np.bool_):
        return obj.item()
    return obj
