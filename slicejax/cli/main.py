"""Command-line interface: ``slicejax COMMAND ...`` (also ``python -m slicejax``).

Every command takes ``--help``; ``--json`` prints one JSON object on stdout while progress
and logs go to stderr; exit status 0 on success, 2 on bad input with a one-line error.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import io
import json
import os
import sys
import time

import numpy as np

import slicejax
from slicejax.defaults import DEFAULT_INTERP, DEFAULT_TRANSFORM, DEFAULT_TRANSFORM_REL, INTERPOLATIONS, TRANSFORMS
from slicejax.errors import InputError, UsageError

__all__ = ["main"]


# bad input to a command: reported as one line, exit status 2
UserError = UsageError


def error_line(prog: str, e) -> str:
    """The one stderr line of a user error: whitespace folded, at most 300 characters (a
    message quoting file bytes or values is cut, not wrapped)."""
    msg = " ".join(str(e).split())
    line = f"{prog}: error: {msg}"
    return line if len(line) <= 300 else line[:297] + "..."


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr (exit status 2), like every
    other bad input, instead of a usage block; ``--help`` still prints the usage."""

    def error(self, message: str):
        self.exit(2, error_line(self.prog, f"{message} (see {self.prog} --help)") + "\n")


def _user_errors() -> tuple[type[BaseException], ...]:
    """What a command reports as one line with exit status 2: every error of the input."""
    return (InputError,)


def source(material: str | None = None, bsdf: str | None = None, option: str | None = None):
    """The BRDF source a command names with --material NAME or --bsdf FILE (exactly one); a
    value it cannot use is reported with ``option`` (default: the one of the two given)."""
    from slicejax.io.sources import SourceError, resolve

    if (material is None) == (bsdf is None):
        raise UserError("give exactly one of --material NAME or --bsdf FILE")
    try:
        return resolve(material, bsdf)
    except SourceError as e:
        raise UserError(f"{option or ('--material' if bsdf is None else '--bsdf')} {e}") from None


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _emit(args, obj: dict, text: str | None = None) -> None:
    if getattr(args, "json", False):
        print(json.dumps(obj))
    elif text is not None:
        print(text)
    else:
        for k, v in obj.items():
            print(f"{k}: {v}")


def _setup_jax() -> None:
    """Persistent compilation cache so a second process recompiles nothing."""
    from slicejax.io.compiled import setup_jax

    setup_jax()


# --------------------------------------------------------------------------- commands


def cmd_materials(args) -> int:
    from slicejax.io.materials import library

    lib = library()
    rows = [{"name": s.name, "model": s.model, "source": s.source, "gamma_deg": s.gamma_deg,
             "description": s.description} for s in lib.values()]
    text = "\n".join(f"{r['name']:40s} {r['model']:10s} {r['description'][:60]}" for r in rows)
    _emit(args, {"materials": rows}, text)
    return 0


def _placement_file(args):
    """The placement of ``--placement FILE`` (None without it), refused with --e-s/--a-s/--table."""
    path = getattr(args, "placement", None)
    if path is None:
        return None
    given = [o for o, k in (("--e-s", "e_s"), ("--a-s", "a_s"), ("--table", "table"))
             if getattr(args, k, None) is not None]
    if given:
        raise UserError(f"give --placement FILE or {'/'.join(given)}, not both")
    from slicejax.io.placement_file import load_placement

    return load_placement(path)


def _placement(args, n: int | None = None):
    from slicejax.io.tables import table_placement
    from slicejax.slices import Placement

    table = None
    hv = not getattr(args, "ref2", False)
    from_file = _placement_file(args)
    if from_file is not None:
        if not hv and from_file.hv:
            import dataclasses

            from_file = dataclasses.replace(from_file, hv=False)
        return from_file, table
    if args.e_s is None and args.a_s is None:
        if n is None:
            raise UserError("give --e-s and --a-s (or --placement FILE)")
        placement, table = table_placement(n, getattr(args, "table", None), args.theta_max, args.min_step, hv)
        return placement, table
    elif args.e_s is None or args.a_s is None:
        raise UserError("give both --e-s and --a-s, or neither (then the placement table decides)")
    else:
        e_s, a_s = args.e_s, args.a_s
    return Placement(e_s=e_s, a_s=a_s, theta_max=args.theta_max, min_step=args.min_step, hv=hv), table


def _theta_max(args) -> float:
    """The placement's theta_max: the file's with --placement, else --theta-max."""
    pl = _placement_file(args)
    return args.theta_max if pl is None else pl.theta_max


def _placement_record(placement) -> dict:
    """What the CLI's JSON output adds for a non-uniform placement (nothing for a uniform one)."""
    d = placement.to_dict()
    return {k: d[k] for k in ("elevations", "phi_0") if k in d}


def cmd_slices(args) -> int:
    from slicejax.pipeline import structure_for

    placement, _ = _placement(args)
    summ = structure_for(placement).summary()
    text = (
        f"placement e_s={placement.e_s:g} a_s={placement.a_s:g} theta_max={placement.theta_max:g}"
        + (f" phi_0={placement.phi_0:g}" if placement.phi_0 else "") + "\n"
        f"elevations: {', '.join(f'{e:g}' for e in summ['elevations'])}\n"
        f"subspaces: {summ['subspaces']}\n"
        f"slices: axial {summ['slices']['axial']}, diagonal {summ['slices']['diagonal']}, "
        f"horizontal {summ['slices']['horizontal']} (vertical: their reciprocal images)\n"
        f"n0 (initial samples at intersections): {summ['n0']}\n"
        f"reachable samples (min step {placement.min_step:g} deg): {summ['capacity']}"
    )
    _emit(args, summ, text)
    return 0


def _number(x: str) -> float | None:
    try:
        return float(x)
    except ValueError:
        return None


def _read_dirs_csv(path: str) -> np.ndarray:
    from slicejax.io.files import read_input_text

    text = read_input_text(path, "a CSV file of direction pairs", error=UserError)
    rows = []
    try:
        lines = list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error as e:
        raise UserError(f"{path}: not a CSV file ({e})") from None
    first = True
    for i, row in enumerate(lines):
        if not row or row[0].strip().startswith("#"):
            continue
        vals = [_number(x) for x in row]
        # a header is the first line, of four names; anything else unparseable is bad data
        if first and len(row) == 4 and all(v is None for v in vals):
            first = False
            continue
        first = False
        if any(v is None for v in vals):
            raise UserError(f"{path}: line {i + 1}: {','.join(row)[:80]!r} is not four numbers "
                            "(theta_i, phi_i, theta_v, phi_v in degrees)")
        if len(vals) != 4:
            raise UserError(
                f"{path}: line {i + 1} has {len(vals)} values, expected 4 "
                "(theta_i, phi_i, theta_v, phi_v in degrees)"
            )
        rows.append(vals)
    if not rows:
        raise UserError(f"{path}: no direction pairs (one row per pair: theta_i, phi_i, theta_v, phi_v)")
    d = np.asarray(rows, np.float64).reshape(-1, 4)
    bad = np.flatnonzero(~np.isfinite(d).all(1))
    if len(bad):
        raise UserError(f"{path}: row {bad[0] + 1}: {d[bad[0]].tolist()} is not finite")
    bad = np.flatnonzero((d[:, [0, 2]] < 0).any(1) | (d[:, [0, 2]] > 90).any(1))
    if len(bad):
        raise UserError(f"{path}: row {bad[0] + 1}: theta {d[bad[0], [0, 2]].tolist()} outside [0, 90] degrees")
    return d


def _brdf_lookup(path: str, dirs: np.ndarray) -> np.ndarray:
    """Values of a dense BRDF.h5 at direction pairs: multilinear on the grid, phi periodic;
    only the (theta_i, theta_v) subspaces of the corner nodes are read."""
    from slicejax.io.runs import brdf_grid, read_brdf_nodes

    grid = brdf_grid(path)
    beyond = int((dirs[:, [0, 2]] > grid.theta_max + 1e-9).any(1).sum())
    if beyond:
        _log(f"warning: {beyond} direction pair(s) have theta beyond {path}'s theta_max = "
             f"{grid.theta_max:g} deg; they take the values at theta_max")
    th, ph = grid.theta_step, grid.phi_step
    G, N = len(grid.theta), len(grid.phi)
    ti = np.clip(dirs[:, 0] / th, 0, G - 1)
    tv = np.clip(dirs[:, 2] / th, 0, G - 1)
    pi = np.mod(dirs[:, 1], 360.0) / ph
    pv = np.mod(dirs[:, 3], 360.0) / ph
    out = np.zeros((len(dirs), 3))
    i0 = [np.minimum(np.floor(x).astype(int), G - 2) for x in (ti, tv)]
    j0 = [np.floor(x).astype(int) for x in (pi, pv)]
    fr = [ti - i0[0], tv - i0[1], pi - j0[0], pv - j0[1]]
    corners = np.array([(a, b) for a in (0, 1) for b in (0, 1)])
    nodes = (np.stack(i0, 1)[:, None, :] + corners[None]).reshape(-1, 2)
    data, row, _, _ = read_brdf_nodes(path, nodes)
    lut = np.full((G, G), -1, np.int64)
    for (i, j), k in row.items():
        lut[i, j] = k
    for c in range(16):
        bits = [(c >> k) & 1 for k in range(4)]
        w = np.ones(len(dirs))
        for k in range(4):
            w *= fr[k] if bits[k] else 1 - fr[k]
        out += w[:, None] * data[lut[i0[0] + bits[0], i0[1] + bits[1]], (j0[0] + bits[2]) % N,
                                 (j0[1] + bits[3]) % N]
    return out


def cmd_eval(args) -> int:
    dirs = _read_dirs_csv(args.dirs)
    given = [x is not None for x in (args.material, args.bsdf, args.brdf)]
    if sum(given) != 1:
        raise UserError("give exactly one of --material NAME, --bsdf FILE, --brdf BRDF.h5")
    if args.brdf:
        vals = _brdf_lookup(args.brdf, dirs)
    else:
        from slicejax.brdf import evaluate  # the models: not needed for a table lookup

        vals = evaluate(source(args.material, args.bsdf).brdf, dirs).astype(np.float64)
    if args.json:
        print(json.dumps({"directions": dirs.tolist(), "values": vals.tolist()}))
    else:  # each row echoes its direction pair, so the output stands on its own
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(["theta_i", "phi_i", "theta_v", "phi_v", "r", "g", "b"])
        w.writerows([[f"{x:.9g}" for x in d] + [f"{x:.9g}" for x in row] for d, row in zip(dirs, vals)])
        sys.stdout.write(buf.getvalue())
    return 0


def _check_n(n: int) -> int:
    if n <= 0:
        raise UserError(f"--n {n}: the budget must be a positive number of samples")
    return n


def _check_algorithm(args):
    """Algorithm 1's parameters, bounded so the schedule stays small."""
    from slicejax.pipeline import AlgorithmError, check_algorithm

    try:
        return check_algorithm(args.k, args.p1, args.p2)
    except AlgorithmError as e:
        raise UserError(f"--k/--p1/--p2: {e}") from None


def _check_capacity(n: int, st) -> None:
    """A budget beyond the placement's distinct samples cannot be met (and would wrap int32)."""
    p = st.placement
    if n > st.n_samples:
        raise UserError(
            f"--n {n} is more than the {st.n_samples} distinct samples placement e_s={p.e_s:g}, "
            f"a_s={p.a_s:g}, min_step={p.min_step:g} can reach; choose n <= {st.n_samples} or a "
            "denser placement"
        )


def _exhausted_note(n: int, got: int, st, state, algo) -> str:
    """Why the sampler stopped short of n: no slice interval left to split, or the top-up
    batches after the schedule ran out (sampling.MAX_EXTRA_ITERATIONS)."""
    from slicejax.sampling import MAX_EXTRA_ITERATIONS

    P = algo.p1 + algo.p2
    if int(state.it) > P + MAX_EXTRA_ITERATIONS:
        return (f"the sampler stopped at {got} of n={n} samples: the {P} scheduled batches and "
                f"{MAX_EXTRA_ITERATIONS} top-up batches did not reach n")
    return (f"no candidate left after {got} of n={n} samples: every slice interval of the "
            f"{st.n_samples} reachable samples is measured or shorter than min_step = "
            f"{st.placement.min_step:g} deg")


def cmd_simulate(args) -> int:
    from slicejax import pipeline
    from slicejax.io.files import check_output
    from slicejax.io.reference import prepared_reference
    from slicejax.io.runs import command_line, file_ref, write_run

    t0 = time.perf_counter()
    n = _check_n(args.n)
    _check_algorithm(args)
    src = source(args.material, args.bsdf)
    if args.out is not None:
        check_output(args.out, (src.path, args.table), "--out")
    grid = None if args.no_mre else _grid(args, _theta_max(args))  # bad input fails first
    placement, table = _placement(args, n)
    algo = pipeline.AlgorithmParams(args.k, args.p1, args.p2)
    spec = _transform_spec(args.transform, args.transform_rel)
    st = pipeline.structure_for(placement)
    if n < st.n0:
        raise UserError(
            f"--n {n} is smaller than n0 = {st.n0} (the slice intersections of e_s="
            f"{placement.e_s:g}, a_s={placement.a_s:g}); choose n >= {st.n0} or a sparser placement"
        )
    _check_capacity(n, st)
    _log(f"simulate {src.name}: n={n}, e_s={placement.e_s:g}, a_s={placement.a_s:g}, "
         f"n0={st.n0}" + (f" (placement from {table})" if table else ""))
    state = pipeline.simulate(src.brdf, n, placement, algo, spec)
    dirs, vals, step = pipeline.samples(st, state)
    tf = pipeline.value_transform(spec, state)
    t_acq = time.perf_counter() - t0
    _log(f"  acquired {len(dirs)} samples in {int(state.it)} batches ({t_acq:.1f} s)")
    out = {
        "material": src.name, "n": int(len(dirs)), "n0": st.n0, "e_s": placement.e_s,
        "a_s": placement.a_s, "theta_max": placement.theta_max, "interp": args.interp,
        "method": "ref2" if args.ref2 else "slices", "exhausted": bool(state.exhausted),
        "transform": _transform_record(spec, tf), **_placement_record(placement),
    }
    if bool(state.exhausted):
        _log(f"  note: {_exhausted_note(n, len(dirs), st, state, algo)}")
    if args.out:
        attrs = {"placement": placement.to_dict(), "algorithm": {"n": n, **algo.to_dict()},
                 "source": src.name, "interp": args.interp, "transform": out["transform"],
                 "command": command_line()}
        if src.path:
            ref = file_ref(src.path, args.out, src.fingerprint)
            attrs.update(source_path=ref["path"], source_sha256=ref["sha256"])
        write_run(args.out, dirs, vals, step, attrs)
        out["run"] = str(args.out)
        _log(f"  wrote {args.out}")
    if grid is not None:
        from slicejax.io.progress import step as timed

        ref = prepared_reference(src, placement, grid)
        with timed("  scoring on the grid"):
            mre, left_out = pipeline.grid_mre(placement, state.measured, state.values, ref, grid,
                                              interp=args.interp, transform=tf)
        out["grid"] = grid.to_dict()
        out["mre_percent"] = mre
        out["left_out"] = left_out
    out["seconds"] = time.perf_counter() - t0
    text = (f"{src.name}: n={out['n']} (n0={st.n0}, e_s={placement.e_s:g}, a_s={placement.a_s:g})"
            + (f", MRE {out['mre_percent']:.3f} %" if "mre_percent" in out else "")
            + f", {out['seconds']:.1f} s")
    _emit(args, out, text)
    return 0


def cmd_reconstruct(args) -> int:
    from slicejax.io.files import check_output
    from slicejax.io.runs import command_line, file_ref, read_run, write_brdf

    t0 = time.perf_counter()
    check_output(args.out, (args.run,), "--out")
    run = read_run(args.run)
    placement = run.placement
    grid = _grid(args, placement.theta_max)
    rec, spec = run_slices(args, run)
    interp, tf = rec.interp, rec.transform
    _log(f"reconstruct {args.run}: {len(run.directions)} samples, interp {interp}, transform {spec.kind}")
    from slicejax.io.progress import step as timed

    with timed("  reconstructing on the grid"):
        brdf = rec.on_grid(grid)
    std, noise = _noise_std(args, rec, grid)
    record = _transform_record(spec, tf)
    ref = file_ref(args.run, args.out)
    write_brdf(args.out, brdf, grid, {"run": ref["path"], "run_sha256": ref["sha256"], "interp": interp,
                                      "transform": record, "placement": placement.to_dict(),
                                      "source": run.attrs.get("source", ""), "command": command_line(),
                                      **({"noise": noise} if noise else {})}, std=std)
    out = {"path": str(args.out), "shape": list(brdf.shape), "interp": interp, "transform": record,
           "seconds": time.perf_counter() - t0}
    _emit(args, out, f"wrote {args.out} {brdf.shape} ({out['seconds']:.1f} s)")
    return 0


def _noise_std(args, rec, grid):
    """(/std, its noise record) under ``--noise-sigma``/``--noise-floor``, else (None, None)."""
    rel, floor = getattr(args, "noise_sigma", None), getattr(args, "noise_floor", None)
    if rel is None and floor is None:
        return None, None
    rel, floor = float(rel or 0.0), float(floor or 0.0)
    for name, v in (("--noise-sigma", rel), ("--noise-floor", floor)):
        if not (np.isfinite(v) and v >= 0):
            raise UserError(f"{name} {v:g} must be a finite number >= 0")
    from slicejax import pipeline, uncertainty
    from slicejax.io.progress import step as timed

    n = int(np.asarray(rec.measured).sum())
    if n * grid.size > 1e11:  # about 50 ns per value and sample on a small CPU: hours
        _log(f"  --noise-sigma costs about {n} passes over {grid.size:.3g} values; coarser "
             "--theta-step/--phi-step make it minutes (docs/uncertainty.md)")
    with timed(f"  propagating noise through {n} samples"):
        rg = pipeline.recon_geometry(rec.placement, grid)
        std = np.asarray(uncertainty.propagated_std_grid(rg, rec.measured, rec.values, rel, floor, rec.interp,
                                                         rec.transform), np.float32)
    return std, {"model": "independent gaussian, sigma = sqrt((rel * value)^2 + floor^2)", "rel": rel,
                 "floor": floor, "method": "first-order propagation (exact Jacobian)"}


def run_slices(args, run):
    """The slices reconstruction of a measurement table (RUN.h5 or journal) and its transform
    spec: the run's interpolation and value transform unless ``args`` overrides them
    (``--interp``, ``--transform``, ``--transform-rel``)."""
    from slicejax import pipeline
    from slicejax.method import Slices

    if getattr(args, "interp", None) is None and run.attrs.get("interp", DEFAULT_INTERP) not in INTERPOLATIONS:
        raise UserError(f"{args.run}: interp attribute {run.attrs['interp']!r} is not one of "
                        f"{', '.join(INTERPOLATIONS)} (or give --interp)")
    st = pipeline.structure_for(run.placement)
    try:
        measured, values = pipeline.state_from_samples(st, run.directions, run.values)
    except ValueError as e:
        raise UserError(f"{args.run}: {e}") from None
    interp = getattr(args, "interp", None) or run.attrs.get("interp", DEFAULT_INTERP)
    spec = _run_transform(args, run)
    tf = _run_value_transform(spec, run, st, values)
    return Slices(run.placement, measured, values, tf, interp), spec


def _transform_spec(kind: str, rel: float):
    from slicejax.transform import TransformSpec

    try:
        return TransformSpec(kind, rel)
    except ValueError as e:
        raise UserError(f"--transform {kind} --transform-rel {rel:g}: {e}") from None


def _run_transform(args, run):
    """The transform to reconstruct a run with: the options', else the one the run's samples
    were chosen with, else none (files written before transforms existed)."""
    rec = run.attrs.get("transform") or {}
    if not isinstance(rec, dict):
        raise UserError(f"{args.run}: transform attribute {rec!r} is not an object")
    kind = getattr(args, "transform", None) or rec.get("kind", "none")
    rel = getattr(args, "transform_rel", None)
    rel = rel if rel is not None else rec.get("rel", DEFAULT_TRANSFORM_REL)
    try:
        rel = float(rel)
    except (TypeError, ValueError):
        raise UserError(f"{args.run}: transform rel {rel!r} is not a number") from None
    return _transform_spec(kind, rel)


def _run_value_transform(spec, run, st, values):
    """The run's transform with the offset its decisions used: the recorded one where the
    run was made with this kind and rel, else fixed from the run's first batch."""
    from slicejax import pipeline
    from slicejax.transform import ValueTransform

    if spec.kind == "none":
        return None
    rec = run.attrs.get("transform") or {}
    off = rec.get("offset") if isinstance(rec, dict) else None
    if rec.get("kind") == spec.kind and rec.get("rel") == spec.rel and isinstance(off, list) and len(off) == 3:
        off = np.asarray(off, np.float64)
        if np.all(np.isfinite(off)) and np.all(off > 0):
            return ValueTransform(np.asarray(off, np.asarray(values).dtype), spec.kind)
    first = np.zeros(st.n_samples, bool)
    first[st.sample_ids(run.directions[np.asarray(run.step) == 0])] = True
    return pipeline.value_transform(spec, values=values, first=first)


def _transform_record(spec, tf) -> dict:
    """What a file records of the transform: kind, rel and the offset it fixed."""
    return {**spec.to_dict(), "offset": [] if tf is None else tf.to_dict()["offset"]}


def add_transform_options(p, default: bool) -> None:
    p.add_argument("--transform", choices=TRANSFORMS, default=DEFAULT_TRANSFORM if default else None,
                   help="value domain of the sampler's decisions and of the reconstruction: log "
                        "(log(f + d)) or none (the paper's, f itself); default "
                        + (f"{DEFAULT_TRANSFORM}, chosen by measurement (studies/compare/)" if default
                           else "the run's"))
    p.add_argument("--transform-rel", type=float, default=DEFAULT_TRANSFORM_REL if default else None,
                   metavar="REL", help="the log transform's offset d as a fraction of each channel's "
                   "largest intersection value (default " + (f"{DEFAULT_TRANSFORM_REL:g})" if default
                                                             else "the run's)"))


# --------------------------------------------------------------------------- parser


def _add_placement(p, table: bool) -> None:
    p.add_argument("--e-s", type=float, dest="e_s", help="elevation step, degrees")
    p.add_argument("--a-s", type=float, dest="a_s", help="azimuthal step, degrees (divides 360)")
    p.add_argument("--theta-max", type=float, default=80.0, help="maximal elevation (default 80)")
    p.add_argument("--min-step", type=float, default=0.5,
                   help="intervals shorter than this are not split (degrees, default 0.5)")
    if table:
        p.add_argument("--table", help="placement table (CSV or TOML) used when --e-s/--a-s are "
                       "not given; default studies/placement-quick/table1.csv, else the paper's Table 1")
    p.add_argument("--placement", metavar="FILE", help="placement file (TOML or JSON: elevations = "
                   "[0, ..., theta_max] or e_s, a_s, phi_0, theta_max, min_step) instead of "
                   "--e-s/--a-s" + ("/--table" if table else ""))


def _add_grid(p) -> None:
    p.add_argument("--theta-step", type=float, default=2.0,
                   help="evaluation grid step in theta, degrees (default 2: the paper's grid)")
    p.add_argument("--phi-step", type=float, default=2.0,
                   help="evaluation grid step in phi, degrees (default 2)")


def _grid(args, theta_max: float):
    from slicejax.grid import Grid

    try:
        return Grid(args.theta_step, args.phi_step, theta_max)
    except ValueError as e:
        raise UserError(f"evaluation grid: {e}") from None


def _add_source(p) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--material", help="library material name (see `slicejax materials`) or a .toml")
    g.add_argument("--bsdf", help="measured RGL .bsdf file")


def _tabulate(args) -> int:
    from slicejax.io.files import check_output
    from slicejax.mitsuba import tabulate_cmd

    check_output(args.out, [args.src], "--out")
    return tabulate_cmd(args)


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(
        prog="slicejax",
        description="Adaptive slices for acquisition of anisotropic BRDF (Vavra & Filip 2017).",
    )
    ap.add_argument("--version", action="version", version=f"slicejax {slicejax.__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("materials", help="list the material library")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_materials)

    p = sub.add_parser("slices", help="slice structure of a placement")
    _add_placement(p, table=False)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_slices)

    p = sub.add_parser("eval", help="BRDF values at the direction pairs of a CSV file")
    p.add_argument("dirs", metavar="DIRS.csv",
                   help="one pair a row: theta_i, phi_i, theta_v, phi_v (degrees)")
    p.add_argument("--material")
    p.add_argument("--bsdf")
    p.add_argument("--brdf", help="dense BRDF.h5 (multilinear lookup)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("simulate", help="adaptive acquisition on a simulated device, "
                       "reconstruction and MRE on the full grid")
    _add_source(p)
    p.add_argument("--n", type=int, required=True, help="sample budget")
    _add_placement(p, table=True)
    p.add_argument("--interp", choices=INTERPOLATIONS, default=DEFAULT_INTERP,
                   help=f"interpolation along slices (default {DEFAULT_INTERP}, chosen by measurement: "
                        "studies/acquisition/)")
    add_transform_options(p, default=True)
    p.add_argument("--ref2", action="store_true",
                   help="the paper's Ref. [2] variant: axial and diagonal slices only")
    p.add_argument("--k", type=float, default=0.9, help="Algorithm 1's k (default 0.9)")
    p.add_argument("--p1", type=int, default=5, help="Algorithm 1's p1 (default 5)")
    p.add_argument("--p2", type=int, default=5, help="Algorithm 1's p2 (default 5)")
    p.add_argument("--out", help="write the measurement table (RUN.h5)")
    p.add_argument("--no-mre", action="store_true", help="skip the full-grid MRE")
    _add_grid(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("reconstruct", help="dense BRDF (BRDF.h5) from a measurement table")
    p.add_argument("run", metavar="RUN.h5")
    p.add_argument("--out", required=True, metavar="BRDF.h5")
    p.add_argument("--interp", choices=INTERPOLATIONS,
                   help=f"interpolation along slices (default: the run's, else {DEFAULT_INTERP})")
    add_transform_options(p, default=False)
    p.add_argument("--noise-sigma", type=float, metavar="S",
                   help="also write /std: the per-point standard deviation of the reconstruction under "
                   "independent relative Gaussian noise sigma_k = S x value_k on each measured value "
                   "(first-order propagation, docs/uncertainty.md; costs about n_samples / 8 grid "
                   "reconstructions: use coarser --theta-step/--phi-step)")
    p.add_argument("--noise-floor", type=float, metavar="A",
                   help="with --noise-sigma: an absolute noise term A in 1/sr, sigma_k = "
                   "sqrt((S value_k)^2 + A^2) (default 0)")
    _add_grid(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_reconstruct)

    p = sub.add_parser("tabulate", help="a source tabulated on a grid as a dense BRDF.h5 "
                       "(for renderers: the Mitsuba 3 plugin, docs/mitsuba.md)")
    p.add_argument("src", metavar="SRC", help="library material name or .toml, measured RGL .bsdf, "
                   "FIT.h5 or BRDF.h5")
    p.add_argument("--out", required=True, metavar="BRDF.h5")
    p.add_argument("--theta-step", type=float, default=2.0, help="grid step in theta, degrees (default 2)")
    p.add_argument("--phi-step", type=float, default=2.0, help="grid step in phi, degrees (default 2)")
    p.add_argument("--theta-max", type=float, default=80.0,
                   help="last tabulated elevation, degrees (default 80; the lookup clamps beyond it)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_tabulate)

    for mod in _COMMAND_MODULES:
        importlib.import_module(mod).register(sub)
    return ap


# Edge packages that add commands: each module defines ``register(subparsers)`` adding its
# parsers with ``set_defaults(func=...)``; a func returns the exit status and raises a
# ``slicejax.errors.InputError`` (``slicejax.cli.UserError`` for its options) for bad input.
_COMMAND_MODULES: list[str] = ["slicejax.cli.acquire", "slicejax.cli.baseline", "slicejax.cli.render",
                              "slicejax.cli.fit", "slicejax.cli.files", "slicejax.cli.score"]


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not getattr(args, "command", None):
        ap.print_help(sys.stderr)
        return 2
    _setup_jax()
    errors = _user_errors()
    try:
        return int(args.func(args) or 0)
    except errors as e:
        print(error_line(f"slicejax {args.command}", e), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"slicejax {args.command}: interrupted", file=sys.stderr)
        return 130


def run() -> None:
    """The console entry point: :func:`main`, then exit.

    Python's own teardown of JAX's modules takes 0.16 s, about 5 % of a `slicejax simulate`.
    When no HDF5 file is left open this skips it: the atexit handlers run, the standard
    streams are flushed and the process ends with ``os._exit``. Otherwise (and for code that
    calls :func:`main`) the exit is the ordinary one.
    """
    rc = main()
    h5py = sys.modules.get("h5py")
    if h5py is not None and h5py.h5f.get_obj_ids():
        raise SystemExit(rc)
    import atexit

    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


if __name__ == "__main__":  # pragma: no cover
    run()
