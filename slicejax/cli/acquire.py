"""Commands of the runner: ``slicejax plan``, ``slicejax acquire``, ``slicejax device-emulator``.

Registered into the main parser by :func:`register` (``slicejax.cli.main._COMMAND_MODULES``).
Errors of the input (files, URIs, options) are re-raised as ``slicejax.cli.UserError`` so
the CLI prints one line and exits 2. ``acquire`` exits 0 when the run is complete, 1 when
it stopped on a device failure or too many invalid readings (journal intact, ``--resume``
continues), 130 on Ctrl-C.
"""

from __future__ import annotations

import json
import sys

__all__ = ["register"]

EXIT_DEVICE_FAILED = 1
EXIT_INTERRUPTED = 130


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# the options of `acquire` by the AcquireOptions field they set
_OPTION_FLAGS = {"retries": "--retries", "request_size": "--request-size", "backoff_s": "--backoff",
                 "progress_interval_s": "--progress-interval", "max_invalid": "--max-invalid"}


def _invalid_share(f: dict) -> str:
    return (f"{f['bad']} of {f['n']} {f['readings']} readings are invalid ({100 * f['bad'] / f['n']:.1f} %, "
            f"more than --max-invalid {100 * f['share']:g} %): check the device, then --resume"
            + (" with a --max-invalid above that share to accept them" if f["final"] else ""))


# the library's advice (the `advice` key of an error or a stop) as the CLI words it, with its options
_ADVICE = {
    "resume": lambda f: f"{f['journal']}: exists; pass --resume to continue it, or choose a new name",
    "new_journal": lambda f: f"{f['journal']}: {f['name']} is a simulate result, not an acquisition journal; "
                             f"give acquire a new --journal path",
    "device_change": lambda f: f"{f['journal']} was measured with --device {f['old']}, not {f['new']}; "
                               f"--allow-device-change continues it, recording the change",
    "device_describes": lambda f: f"{f['journal']}: the device describes itself otherwise than the journal's "
                                  f"({f['diff']}); --allow-device-change continues on it, recording the change",
    "denser_placement": lambda f: f"{f.get('where', '')}n = {f['n']} is more than the {f['cap']} distinct samples "
                                  f"of the placement e_s={f['e_s']:g}, a_s={f['a_s']:g}; choose n <= {f['cap']} "
                                  f"or a denser placement (smaller --e-s / --a-s)",
    "option": lambda f: (f"{_OPTION_FLAGS[f['option']]} {f['value']!r}: must be {f['expected']}"
                         if f["option"] in _OPTION_FLAGS else None),
    "invalid_share": _invalid_share,
}


def worded(message: str, advice: str | None, facts: dict) -> str:
    """A library message with its advice worded for the command line (the message itself
    when it has none)."""
    word = _ADVICE.get(advice)
    return (word(facts) if word else None) or message


def _user_error(e: Exception, journal=None):
    """The CLI's one-line error for a runner error; one that names the ``journal`` file
    first names its option too."""
    from slicejax.cli import UserError
    from slicejax.io.journal import JournalError

    msg = worded(str(e), getattr(e, "advice", None), getattr(e, "facts", {}))
    if journal is not None and isinstance(e, JournalError) and msg.startswith(str(journal)):
        msg = f"--journal {msg}"  # the library names the file, the CLI its option
    return UserError(" ".join(msg.split()))


def _runner_errors() -> tuple[type[BaseException], ...]:
    from slicejax.io.device_profile import ProfileError
    from slicejax.io.journal import JournalError
    from slicejax.io.plan_file import PlanError
    from slicejax.runner.acquire import AcquireError
    from slicejax.runner.devices import DeviceURIError

    return (AcquireError, DeviceURIError, JournalError, PlanError, ProfileError)


def _load_profile(option: str, path):
    """A device profile; a missing file is named with the option that gave it."""
    from pathlib import Path

    from slicejax.cli import UserError
    from slicejax.io.device_profile import load_profile

    if path and not Path(path).is_file():
        raise UserError(f"{option} {Path(path)}: no such file")
    return load_profile(path)


def _emit(args, obj: dict, text: str) -> None:
    if getattr(args, "json", False):
        print(json.dumps(obj))
    else:
        print(text)


# --------------------------------------------------------------------------- plan


def cmd_plan(args) -> int:
    from slicejax.cli import UserError
    from slicejax.io import plan_file
    from slicejax.pipeline import structure_for
    from slicejax.runner import plan as planmod
    from slicejax.slices import Placement

    try:
        if args.show:
            if args.n is not None or args.out:
                raise UserError("--show PLAN takes no --n or --out")
            p = plan_file.read_plan(args.show)
            _emit(args, {**p.summary(), "path": args.show, "estimate": p.estimate}, planmod.describe(p))
            return 0
        if args.n is None or not args.out:
            raise UserError("give --n N and --out PLAN.(json|h5), or --show PLAN")
        if args.n <= 0:
            raise UserError(f"--n {args.n}: the budget must be a positive number of samples")
        if not str(args.out).lower().endswith((".json", ".h5", ".hdf5")):
            raise UserError(f"--out {args.out}: a plan is .json or .h5")
        from slicejax.io.files import check_output
        from slicejax.transform import TransformSpec

        check_output(args.out, (args.table, args.device_profile), "--out")
        try:
            transform = TransformSpec(args.transform, args.transform_rel)
        except ValueError as e:
            raise UserError(str(e)) from None
        table = ""
        placement = None
        if args.placement is not None:
            given = [o for o, k in (("--e-s", "e_s"), ("--a-s", "a_s"), ("--table", "table"))
                     if getattr(args, k) is not None]
            if given:
                raise UserError(f"give --placement FILE or {'/'.join(given)}, not both")
            from slicejax.io.placement_file import load_placement

            placement = load_placement(args.placement)
        elif args.e_s is None and args.a_s is None:
            from slicejax.io.tables import table_placement

            placement, table = table_placement(args.n, args.table, args.theta_max, args.min_step)
        elif args.e_s is None or args.a_s is None:
            raise UserError("give both --e-s and --a-s, or neither (then the placement table decides)")
        algo = plan_file.check_algorithm(args.k, args.p1, args.p2)
        if placement is None:
            placement = Placement(e_s=args.e_s, a_s=args.a_s, theta_max=args.theta_max, min_step=args.min_step)
        e_s, a_s = placement.e_s, placement.a_s
        st = structure_for(placement)
        if args.n < st.n0:
            raise UserError(f"--n {args.n} is smaller than n0 = {st.n0} (the slice intersections of "
                            f"e_s={e_s:g}, a_s={a_s:g})")
        plan_file.check_budget(args.n, placement)
        profile = _load_profile("--device-profile", args.device_profile)
        material = None if args.no_estimate else args.estimate_material
        if material:
            from slicejax.cli.main import source

            source(material=material, option="--estimate-material")  # fail early, on an unknown name
        _log(f"plan: n={args.n}, e_s={e_s:g}, a_s={a_s:g}, n0={st.n0}"
             + (f" (placement from {table})" if table else "")
             + (f"; estimating on {material} with {profile.name}" if material else ""))

        def progress(sampler):
            _log(f"  estimate: {sampler.measured}/{args.n} samples, batch {sampler.batch}")

        p = planmod.make_plan(args.n, placement, table, algo, profile, material, progress, transform)
        plan_file.write_plan(p, args.out)
        _log(f"  wrote {args.out}")
        _emit(args, {**p.summary(), "path": str(args.out)}, planmod.describe(p))
        return 0
    except _runner_errors() as e:
        raise _user_error(e) from None


# --------------------------------------------------------------------------- acquire


def cmd_acquire(args) -> int:
    from slicejax.io.journal import check_journal_path
    from slicejax.io.plan_file import read_plan
    from slicejax.runner import devices
    from slicejax.runner.acquire import AcquireOptions, acquire

    try:
        opts = AcquireOptions(retries=args.retries, backoff_s=args.backoff, request_size=args.request_size,
                              fsync=not args.no_fsync, progress_interval_s=args.progress_interval,
                              max_invalid=args.max_invalid, allow_device_change=args.allow_device_change)
        opts.check()
        check_journal_path(args.journal)
        from slicejax.io.files import check_output

        check_output(args.journal, (args.plan,), "--journal")
        plan = read_plan(args.plan)
        device = devices.from_uri(args.device)
        header = [f"acquire: {args.plan} (n={plan.n}, e_s={plan.placement.e_s:g}, a_s={plan.placement.a_s:g}) "
                  f"on {args.device} -> {args.journal}" + (" (resume)" if args.resume else "")]

        def log(msg: str) -> None:
            if header:  # printed with the run's first line: a refused run says one line only
                _log(header.pop())
            _log(msg)

        res = acquire(plan, device, args.journal, uri=args.device, plan_path=args.plan, resume=args.resume,
                      options=opts, log=log)
        if res.stopped is not None:
            res.stopped = worded(res.stopped, res.advice, res.facts)
            log(f"acquire: stopped: {res.stopped}; {res.n} samples journaled in {res.journal} "
                f"(continue with --resume)")
        if header:  # a run that had nothing to say (a complete journal resumed)
            _log(header.pop())
    except _runner_errors() as e:
        raise _user_error(e, args.journal) from None
    d = res.to_dict()
    text = (f"{args.journal}: {res.n}/{res.budget} samples, "
            + ("complete" if res.complete else f"stopped ({res.stopped})")
            + f"; this session {res.measured_now} measured, {res.replayed} replayed, "
              f"{res.remeasured} re-measured, {res.still_invalid} still invalid, {res.retries} retries")
    _emit(args, d, text)
    if res.complete:
        return 0
    return EXIT_INTERRUPTED if res.interrupted else EXIT_DEVICE_FAILED


# --------------------------------------------------------------------------- emulator


def _check_option(name: str, value, expected: str, ok) -> None:
    """UserError naming the option, its value and what it takes, unless ``ok(value)``."""
    from slicejax.cli import UserError

    if value is not None and not ok(value):
        raise UserError(f"--{name} {value!r}: expected {expected}")


def _check_emulator_options(args) -> None:
    import math

    from slicejax.runner.devices import MAX_TIMEOUT_S

    def seconds(lo_ok: bool):
        return lambda x: math.isfinite(x) and (x >= 0 if lo_ok else x > 0) and x <= MAX_TIMEOUT_S

    _check_option("port", args.port, "an integer in 0..65535 (0 picks a free port)", lambda x: 0 <= x <= 65535)
    _check_option("noise", args.noise, "a finite number >= 0 (relative sigma)", lambda x: math.isfinite(x) and x >= 0)
    _check_option("seed", args.seed, "an integer >= 0", lambda x: x >= 0)
    _check_option("fault-seed", args.fault_seed, "an integer >= 0", lambda x: x >= 0)
    _check_option("dead-after", args.dead_after, "an integer >= 0 (requests answered)", lambda x: x >= 0)
    _check_option("latency", args.latency, f"a finite number of seconds in [0, {MAX_TIMEOUT_S:g}]", seconds(True))
    _check_option("idle-timeout", args.idle_timeout, f"a finite number of seconds in (0, {MAX_TIMEOUT_S:g}]",
                  seconds(False))
    _check_option("max-seconds", args.max_seconds, f"a finite number of seconds in (0, {MAX_TIMEOUT_S:g}]",
                  seconds(False))
    _check_option("busy-wait", args.busy_wait, f"a finite number of seconds in [0, {MAX_TIMEOUT_S:g}]",
                  seconds(True))


def cmd_emulator(args) -> int:
    from slicejax.cli import UserError
    from slicejax.runner import devices
    from slicejax.runner.emulator import HOST, run_emulator

    _check_emulator_options(args)
    try:
        profile = None
        if args.profile:
            profile = _load_profile("--profile", args.profile)
        faults = devices.parse_faults(args.faults or "")
        dev = devices.SimulatedDevice(args.material, noise=args.noise, seed=args.seed, latency=args.latency,
                                      faults=faults, fault_seed=args.fault_seed, dead_after=args.dead_after,
                                      profile=profile)
    except _runner_errors() as e:
        raise _user_error(e) from None

    def ready(emu):
        info = {"host": HOST, "port": emu.port, "material": dev.material, "protocol": devices.PROTOCOL_VERSION,
                "uri": f"tcp://{HOST}:{emu.port}"}
        _log(f"device-emulator: {dev.material} on tcp://{HOST}:{emu.port} (protocol {devices.PROTOCOL_VERSION})")
        if args.json:
            print(json.dumps(info), flush=True)

    try:
        emu = run_emulator(dev, args.port, args.idle_timeout, args.max_seconds, on_ready=ready,
                           busy_wait=args.busy_wait)
    except OSError as e:
        raise UserError(f"--port {args.port}: cannot listen on {HOST} ({e.strerror or e})") from None
    _log(f"device-emulator: served {emu.connections} connections, {emu.requests} requests, "
         f"{emu.busy} connections answered busy")
    return 0


# --------------------------------------------------------------------------- parsers


def register(sub) -> None:
    """Add ``plan``, ``acquire`` and ``device-emulator`` to the CLI's subparsers."""
    from slicejax.cli import add_transform_options

    p = sub.add_parser("plan", help="acquisition plan: placement, parameters, initial directions "
                       "in measurement order, time estimate on a device profile")
    p.add_argument("--n", type=int, help="sample budget")
    p.add_argument("--table", help="placement table (CSV or TOML); default studies/placement-quick/table1.csv, "
                   "else the paper's Table 1")
    p.add_argument("--e-s", type=float, dest="e_s", help="elevation step, degrees (instead of the table)")
    p.add_argument("--a-s", type=float, dest="a_s", help="azimuthal step, degrees (instead of the table)")
    p.add_argument("--theta-max", type=float, default=80.0, help="maximal elevation, degrees (default 80)")
    p.add_argument("--min-step", type=float, default=0.5, help="shortest interval split, degrees (default 0.5)")
    p.add_argument("--placement", metavar="FILE", help="placement file (TOML or JSON: elevations = "
                   "[0, ..., theta_max] or e_s, a_s, phi_0, theta_max, min_step) instead of --e-s/--a-s/--table")
    p.add_argument("--k", type=float, default=0.9, help="Algorithm 1's k (default 0.9)")
    p.add_argument("--p1", type=int, default=5, help="Algorithm 1's p1 (default 5)")
    p.add_argument("--p2", type=int, default=5, help="Algorithm 1's p2 (default 5)")
    add_transform_options(p, default=True)
    p.add_argument("--device-profile", metavar="PROFILE.toml",
                   help="device profile (default configs/devices/generic-4axis.toml)")
    p.add_argument("--estimate-material", default="kurt-brushed-aluminium",
                   help="material of the simulated run that prices the adaptive batches "
                        "(default kurt-brushed-aluminium)")
    p.add_argument("--no-estimate", action="store_true", help="skip the time estimate")
    p.add_argument("--out", metavar="PLAN.(json|h5)", help="plan file to write")
    p.add_argument("--show", metavar="PLAN", help="print an existing plan instead")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("acquire", help="run a plan on a device, journaled and resumable")
    p.add_argument("plan", metavar="PLAN", help="plan file (slicejax plan --out)")
    p.add_argument("--device", required=True, metavar="URI",
                   help="sim:MATERIAL[?noise=σ&seed=s&latency=S&faults=kind:p,...] or tcp://HOST:PORT")
    p.add_argument("--journal", required=True, metavar="RUN.h5", help="measurement journal (RUN.h5 layout)")
    p.add_argument("--resume", action="store_true", help="continue the journal (starts it when missing)")
    p.add_argument("--retries", type=int, default=5, help="retries of a failed device request (default 5)")
    p.add_argument("--backoff", type=float, default=0.5,
                   help="seconds before the first retry, doubling each time (default 0.5)")
    p.add_argument("--request-size", type=int, default=1, help="direction pairs per device request (default 1)")
    p.add_argument("--no-fsync", action="store_true",
                   help="do not fsync the journal after each request (survives a killed process, "
                        "not a power cut)")
    p.add_argument("--progress-interval", type=float, default=5.0,
                   help="seconds between progress lines on stderr (default 5)")
    p.add_argument("--max-invalid", type=float, default=0.01, metavar="SHARE",
                   help="stop (exit 1, resumable) when clearly more than this share of a session's "
                        "readings is invalid twice (judged from 50 readings on), or more than it of the "
                        "journal's at the end (default 0.01 = 1 %%)")
    p.add_argument("--allow-device-change", action="store_true",
                   help="resume on another device, or one that describes itself otherwise; the change is "
                        "recorded in the journal (device_changes)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_acquire)

    p = sub.add_parser("device-emulator", help="serve a simulated device over the TCP line protocol "
                       "on 127.0.0.1 (tests, demos)")
    p.add_argument("--port", type=int, required=True, help="TCP port on 127.0.0.1 (0: a free one, reported)")
    p.add_argument("--material", required=True, help="library material, material .toml or .bsdf file")
    p.add_argument("--noise", type=float, default=0.0, help="relative noise sigma (default 0)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--latency", type=float, default=0.0, help="seconds per request (default 0)")
    p.add_argument("--faults", help="kind:probability,... (kinds: timeout, drop, nan, negative, inf, huge, "
                   "status)")
    p.add_argument("--fault-seed", type=int, help="seed of the fault draws (default: a fresh one per process, "
                   "so a restarted emulator draws new faults)")
    p.add_argument("--dead-after", type=int, help="requests answered before an outage")
    p.add_argument("--profile", help="device profile TOML: keep a virtual clock (CLOCK command)")
    p.add_argument("--idle-timeout", type=float, default=300.0,
                   help="seconds without a command before a client is disconnected and, when no "
                        "client is served, before exiting (default 300)")
    p.add_argument("--max-seconds", type=float, default=86400.0, help="lifetime in seconds (default 86400)")
    p.add_argument("--busy-wait", type=float, default=2.0,
                   help="seconds a connection waits while another client is served before it is "
                        "answered 'ERR busy' (default 2)")
    p.add_argument("--json", action="store_true", help="print {host, port, uri} on stdout when listening")
    p.set_defaults(func=cmd_emulator)
