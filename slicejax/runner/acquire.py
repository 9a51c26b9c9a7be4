"""The hardware runner: a plan, a device and a journal in, a measured table out.

The runner drives the same :class:`slicejax.sampling.Sampler` that a simulation runs in a
``lax.while_loop``, from a host loop (:class:`slicejax.runner._host.HostSampler`): the
pending batch is ordered for travel (:func:`slicejax.runner.plan.order_batch`), measured
request by request, every reading journaled (:class:`slicejax.io.journal.Journal`)
before the next request, and the batch's values handed to ``step`` for the next batch.

Resume is a replay: the journaled values are fed batch by batch through the same ``step``,
which reproduces the sampler state exactly; inside the batch that was interrupted the
journaled samples are a prefix of the batch's (deterministic) order, and the run continues
with the rest. With a device whose readings depend only on the sample (the simulated
device's noise is a function of (seed, sample)), a run killed any number of times and
resumed writes the same journal as one that was never interrupted.

Reliability rules:

* device errors (timeouts, dropped connections) are retried ``retries`` times with
  exponential backoff, reopening the device each time; then the run stops cleanly, the
  journal closed and resumable;
* a reading that is non-finite, negative, beyond float32 range or flagged by the device is
  measured once more; the row records whether that helped (flags in
  :mod:`slicejax.io.journal`) and the result reports it; a session whose readings are
  invalid twice clearly more often than ``max_invalid`` (judged from ``INVALID_CHECK_AFTER``
  readings on), or a journal that holds more than that share at the end, stops the run,
  resumable, rather than being reported complete;
* the journal records the device's URI and self-description (what ``open()`` returns); a
  resume on another device, or a device that describes itself otherwise, is refused unless
  ``allow_device_change``, and then each change is recorded with the row where it began;
* one process at a time: the journal's lock is taken before anything is read or written;
* SIGINT (Ctrl-C) stops after the current request; a second SIGINT stops at once (the
  write-ahead log keeps the journal safe even then).

Messages name values and files, not command-line options: an error or a stop whose advice
names an option carries ``advice`` (a key) and ``facts``, which the CLI words with its flags.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import jax
import numpy as np

from slicejax.errors import UsageError
from slicejax.io.files import Advised
from slicejax.io.journal import (
    FLAG_INVALID,
    FLAG_OK,
    FLAG_REMEASURED,
    Journal,
    JournalError,
    JournalLock,
    check_journal_path,
    wal_path,
)
from slicejax.io.plan_file import Plan, check_budget
from slicejax.io.progress import format_line
from slicejax.io.runs import command_line
from slicejax.pipeline import structure_for
from slicejax.runner._host import HostSampler
from slicejax.runner.devices import MAX_BATCH, DeviceError, DeviceProtocolError, Reading
from slicejax.runner.plan import order_batch
from slicejax.runner.profile import axis_positions

__all__ = ["AcquireOptions", "AcquireResult", "AcquireError", "acquire", "reading_valid",
           "INVALID_CHECK_AFTER"]

INVALID_CHECK_AFTER = 50  # rows before the invalid share is judged (a few bad ones early mean little)
MAX_RETRIES = 1000
_F32_MAX = float(np.finfo(np.float32).max)


class AcquireError(Advised, UsageError):
    """Bad options of an acquisition (one-line message; advice "option" names the
    :class:`AcquireOptions` field, its value and what it takes)."""


def reading_valid(values, status) -> np.ndarray:
    """(B,) True where a reading is usable: status 0 and every channel finite, >= 0 and
    within float32 range (the sampler's precision: beyond it a value becomes inf)."""
    v = np.asarray(values, np.float64).reshape(-1, 3)
    with np.errstate(invalid="ignore"):
        ok = np.all(np.isfinite(v) & (v >= 0) & (v <= _F32_MAX), axis=1)
    return ok & (np.asarray(status).reshape(-1) == 0)


@dataclass(frozen=True)
class AcquireOptions:
    """How the runner treats the device and the journal.

    Attributes:
        retries: retries of a failed request before the run stops.
        backoff_s: wait before the first retry, seconds; doubles with each retry.
        backoff_max_s: longest wait between retries, seconds.
        request_size: direction pairs per device request.
        fsync: fsync the journal's write-ahead log after every request.
        progress_interval_s: seconds between progress lines on stderr (0: every request).
        max_invalid: largest share of journal rows invalid twice (flag 2) before the run
            stops (0..1).
        allow_device_change: resume with another device or one that describes itself
            otherwise (the change is recorded in the journal).
    """

    retries: int = 5
    backoff_s: float = 0.5
    backoff_max_s: float = 30.0
    request_size: int = 1
    fsync: bool = True
    progress_interval_s: float = 5.0
    max_invalid: float = 0.01
    allow_device_change: bool = False

    def check(self) -> None:
        """Refuse options that cannot run (one line naming the field, its value and what it takes)."""
        def refuse(name, v, what):
            raise AcquireError(f"{name} {v!r}: must be {what}", "option", option=name, value=v, expected=what)

        def num(name, v, lo, hi, what):
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not math.isfinite(v) or not lo <= v <= hi:
                refuse(name, v, what)

        for name, v in (("retries", self.retries), ("request_size", self.request_size)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                refuse(name, v, "an integer")
        num("retries", self.retries, 0, MAX_RETRIES, f"an integer in 0..{MAX_RETRIES}")
        num("request_size", self.request_size, 1, MAX_BATCH, f"an integer in 1..{MAX_BATCH}")
        num("backoff_s", self.backoff_s, 0, 86400, "a finite number of seconds in [0, 86400]")
        num("backoff_max_s", self.backoff_max_s, 0, 86400, "a finite number of seconds in [0, 86400]")
        num("progress_interval_s", self.progress_interval_s, 0, 1e12, "a finite number of seconds >= 0")
        num("max_invalid", self.max_invalid, 0, 1, "a share in [0, 1] (0.01 = 1 %)")


@dataclass
class AcquireResult:
    """What a call of :func:`acquire` did (its ``to_dict`` is the ``--json`` output)."""

    n: int
    budget: int
    complete: bool
    exhausted: bool
    batches: int
    journal: str
    device: str
    stopped: str | None = None
    interrupted: bool = False
    resumed: bool = False
    replayed: int = 0
    measured_now: int = 0
    remeasured: int = 0
    still_invalid: int = 0
    invalid_rows: list = field(default_factory=list)
    device_errors: dict = field(default_factory=dict)
    retries: int = 0
    seconds: float = 0.0
    device_stats: dict = field(default_factory=dict)
    device_clock_s: float | None = None
    journal_notes: list = field(default_factory=list)
    flags_total: dict = field(default_factory=dict)
    exhausted_reason: str | None = None
    device_info: dict | None = None
    device_changed: bool = False
    # the stop's advice key and facts (as on an Advised error), for callers that word it
    advice: str | None = field(default=None, repr=False)
    facts: dict = field(default_factory=dict, repr=False)

    def to_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k not in ("advice", "facts")}
        d["rate_per_s"] = self.measured_now / self.seconds if self.seconds > 0 else None
        return d


class _Stop(Exception):
    """Ends the measuring loop cleanly (reason in args[0]; advice and facts as on an Advised error)."""

    def __init__(self, reason: str, advice: str | None = None, **facts):
        super().__init__(reason)
        self.advice, self.facts = advice, facts


class _Runner:
    def __init__(self, plan: Plan, device, uri: str, opts: AcquireOptions, log, on_open=None):
        self.plan, self.device, self.uri, self.opts, self.log = plan, device, uri, opts, log
        self.on_open = on_open  # called with what each open() returned (identity check)
        self.is_open = False
        self.stop_requested = False
        self.errors: dict[str, int] = {}
        self.retries = 0

    # -- device with retries
    def _sleep(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        for _ in range(100000):  # bounded: wakes every 50 ms to notice Ctrl-C
            left = end - time.monotonic()
            if left <= 0 or self.stop_requested:
                return
            time.sleep(min(left, 0.05))

    def request(self, directions: np.ndarray) -> Reading:
        o = self.opts
        for attempt in range(o.retries + 1):
            try:
                if not self.is_open:
                    info = self.device.open()
                    self.is_open = True
                    if self.on_open is not None:
                        self.on_open(info)
                r = self.device.measure(directions)
                v = np.asarray(r.values, np.float64).reshape(-1, 3)
                s = np.asarray(r.status, np.int64).reshape(-1)
                if len(v) != len(directions) or len(s) != len(directions):
                    raise DeviceProtocolError(f"device answered {len(v)} values for {len(directions)} pairs")
                return Reading(v, s)
            except DeviceError as e:
                kind = type(e).__name__
                self.errors[kind] = self.errors.get(kind, 0) + 1
                try:
                    self.device.close()
                except Exception:  # noqa: BLE001 - closing a broken device may fail any way
                    pass
                self.is_open = False
                if attempt == o.retries:
                    raise _Stop(f"device failed {o.retries + 1} times in a row; last: {e}") from None
                wait = min(o.backoff_s * 2**attempt, o.backoff_max_s)
                self.log(f"acquire: device error ({e}); retry {attempt + 1}/{o.retries} in {wait:.2g} s")
                self.retries += 1
                self._sleep(wait)
                if self.stop_requested:
                    raise _Stop("interrupted") from None
            except DeviceProtocolError as e:
                raise _Stop(f"device protocol: {e}") from None
        raise AssertionError("unreachable")

    def measure(self, directions: np.ndarray):
        """Values (B, 3), flags (B,) and (row-local index, first, second) of still-bad
        readings; invalid readings are measured once more."""
        r = self.request(directions)
        v = r.values.copy()
        bad = ~reading_valid(r.values, r.status)
        flags = np.full(len(v), FLAG_OK, np.int64)
        still = []
        if bad.any():
            idx = np.flatnonzero(bad)
            r2 = self.request(directions[idx])
            bad2 = ~reading_valid(r2.values, r2.status)
            for j, i in enumerate(idx):
                if bad2[j]:
                    flags[i] = FLAG_INVALID
                    still.append((int(i), v[i].tolist(), r2.values[j].tolist()))
                    # keep the sampler defined: a negative reading counts as 0 (clipped), one
                    # that is non-finite or beyond float32 (inf in the sampler) as 0 too; the
                    # flag tells reconstruct users which rows
                    x = r2.values[j]
                    with np.errstate(invalid="ignore"):
                        v[i] = np.where(np.isfinite(x) & (np.abs(x) <= _F32_MAX), np.maximum(x, 0.0), 0.0)
                else:
                    flags[i] = FLAG_REMEASURED
                    v[i] = r2.values[j]
        return v, flags, still


def _json_norm(obj):
    """``obj`` as it reads back from the journal's JSON attributes (tuples as lists, ...)."""
    try:
        return json.loads(json.dumps(obj, default=str))
    except (TypeError, ValueError):
        return {"unrecorded": str(obj)[:200]}


def device_key(uri: str) -> str:
    """What names the device in a URI: ``sim:MATERIAL`` (noise and seed are in its
    self-description; faults, latency and clocks describe a session, not the device) or
    ``tcp://HOST:PORT`` (timeouts are the client's)."""
    uri = str(uri).strip()
    if uri.startswith("sim:"):
        return "sim:" + uri[4:].partition("?")[0]
    if uri.startswith("tcp://"):
        try:
            s = urlsplit(uri)
            return f"tcp://{s.hostname}:{s.port}"
        except ValueError:
            return uri
    return uri


def _current_identity(attrs: dict) -> tuple[str | None, object]:
    """(URI, self-description) the journal's rows were last measured with."""
    ch = attrs.get("device_changes")
    if isinstance(ch, list) and ch and isinstance(ch[-1], dict):
        return ch[-1].get("device"), ch[-1].get("info")
    return attrs.get("device"), attrs.get("device_info")


def _short(obj) -> str:
    return json.dumps(obj, sort_keys=True, default=str)[:90]


def _diff(old, new) -> str:
    """What differs between two self-descriptions, briefly: ``seed 2 -> 3, noise ...``."""
    if not (isinstance(old, dict) and isinstance(new, dict)):
        return f"{_short(old)[:40]} -> {_short(new)[:40]}"
    keys = [k for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
    return ", ".join(f"{k} {_short(old.get(k))[:24]} -> {_short(new.get(k))[:24]}" for k in keys)[:110]


def _journal_attrs(plan: Plan, plan_path: str, uri: str, sampler: HostSampler) -> dict:
    return {
        "placement": plan.placement.to_dict(),
        "algorithm": {"n": plan.n, **plan.algorithm.to_dict()},
        "transform": plan.transform.to_dict(),
        "plan": {"path": str(plan_path), "fingerprint": plan.fingerprint(), "ordering": plan.ordering,
                 "profile": plan.profile.name},
        "device": uri,
        "source": uri.split("?")[0][4:] if uri.startswith("sim:") else uri,
        "sampler": {"dtype": sampler.dtype, "jax": jax.__version__,
                    "x64": bool(jax.config.read("jax_enable_x64"))},
        "command": command_line(),
    }


def acquire(plan: Plan, device, journal_path, *, uri: str = "", plan_path: str = "",
            resume: bool = False, options: AcquireOptions = AcquireOptions(),
            log=None) -> AcquireResult:
    """Run (or resume) a plan on a device, journaling every reading.

    Args:
        plan: the acquisition plan.
        device: an object speaking the device protocol (:mod:`slicejax.runner.devices`).
        journal_path: the RUN.h5 journal.
        uri: the device's URI (recorded in the journal).
        plan_path: the plan's file (recorded).
        resume: continue an existing journal (a missing one is started).
        options: retries, backoff, request size, fsync, progress, invalid share, device
            change.
        log: a function taking one line (default: stderr).

    Returns:
        An :class:`AcquireResult`; ``complete`` is False when the run stopped (device
        failure, too many invalid readings, interrupt) with the journal closed and
        resumable: ``stopped`` says why (the caller reports it; ``log`` only follows the run).

    Raises:
        AcquireError: bad options.
        PlanError: a budget beyond the placement's capacity.
        JournalError: the journal is in use by another process, is not a journal, exists
            (without ``resume``), belongs to another plan or another device, or does not
            follow this plan; the journal path cannot be written.
    """
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    options.check()
    check_budget(plan.n, plan.placement)
    journal_path = check_journal_path(journal_path)
    # taken before anything is read, so a second process is refused at once and nothing
    # it does can touch a live journal
    with JournalLock(journal_path) as lock:
        return _acquire_locked(plan, device, journal_path, lock, uri, plan_path, resume, options, log)


def _acquire_locked(plan: Plan, device, journal_path: Path, lock: JournalLock, uri: str, plan_path: str,
                    resume: bool, options: AcquireOptions, log) -> AcquireResult:
    t0 = time.monotonic()
    placement = plan.placement
    st = structure_for(placement)
    sampler = HostSampler(placement, plan.algorithm, plan.n, plan.transform)
    attrs = _journal_attrs(plan, plan_path, uri, sampler)
    exists = journal_path.exists() or wal_path(journal_path).exists()
    uri_changed = False
    if resume and exists:
        def check(jattrs: dict, jrows) -> None:
            """Refuse another plan's or another device's journal on the read-only look,
            before anything is written (a refused resume leaves the files as they were)."""
            nonlocal uri_changed
            jp = jattrs.get("plan")
            fp = jp.get("fingerprint") if isinstance(jp, dict) else None
            if fp != plan.fingerprint():
                raise JournalError(f"{journal_path} was written for another plan "
                                   f"(fingerprint {str(fp)[:12]}, this plan {plan.fingerprint()[:12]})")
            old_uri, _ = _current_identity(jattrs)
            uri_changed = isinstance(old_uri, str) and device_key(old_uri) != device_key(uri)
            if uri_changed and not options.allow_device_change:
                raise JournalError(f"{journal_path} was measured with device {old_uri[:60]}, not {uri[:60]}; "
                                   f"allowing a device change continues it, recording the change",
                                   "device_change", journal=str(journal_path), old=old_uri[:60], new=uri[:60])

        journal = Journal.resume(journal_path, fsync=options.fsync, lock=lock, check=check)
        old = journal.attrs.get("sampler", {})
        if isinstance(old, dict) and (old.get("dtype"), old.get("x64")) != (sampler.dtype, attrs["sampler"]["x64"]):
            log(f"acquire: warning: the journal was written with sampler dtype {old.get('dtype')}, "
                f"now {sampler.dtype}; the replay may not follow it")
        for note in journal.notes:
            log(f"acquire: journal: {note}")
    else:
        if resume:
            log(f"acquire: {journal_path}: no journal yet, starting one")
        journal = Journal.create(journal_path, attrs, fsync=options.fsync, lock=lock)

    res = AcquireResult(n=len(journal), budget=plan.n, complete=False, exhausted=False, batches=0,
                        journal=str(journal_path), device=uri, resumed=bool(resume and exists),
                        journal_notes=list(journal.notes))
    opens = [0]

    def on_open(info) -> None:
        """Check each open's self-description against the journal's device (first open of
        a session: refuse as bad input; a later one: the device changed under the run)."""
        info = _json_norm(info if isinstance(info, dict) else {"description": info})
        res.device_info = info
        first = opens[0] == 0
        opens[0] += 1
        changed_uri = uri_changed and first
        _, old_info = _current_identity(journal.attrs)
        if not changed_uri and old_info is None:
            journal.update_attrs(device_info=info)  # the journal's first device description
            return
        if not changed_uri and old_info == info:
            return
        if not options.allow_device_change:
            msg = f"the device describes itself otherwise than the journal's ({_diff(old_info, info)})"
            if first:
                raise JournalError(f"{journal_path}: {msg}; allowing a device change continues on it, "
                                   f"recording the change", "device_describes", journal=str(journal_path),
                                   diff=_diff(old_info, info))
            raise _Stop(f"the device changed during the run: {msg}")
        changes = list(journal.attrs.get("device_changes") or [])
        changes.append({"row": len(journal), "device": uri, "info": info,
                        "time": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")})
        journal.update_attrs(device_changes=changes)
        res.device_changed = True
        log(f"acquire: device change recorded at row {len(journal)}: {uri[:80]} {_short(info)}")

    runner = _Runner(plan, device, uri, options, log, on_open)
    rows = journal.rows()
    row_ids = st.sample_ids(rows.directions) if len(rows) else np.zeros(0, np.int64)
    cursor = 0
    pos = np.asarray(plan.profile.home, np.float64)
    initial_ids = st.sample_ids(plan.initial_directions)
    n_invalid = [int(np.sum(rows.flag == FLAG_INVALID)), 0]  # in the journal, in this session

    def check_invalid(final: bool = False) -> None:
        """Judge this session's readings once there are enough (a fixed device resumes
        cleanly), and the whole journal at the end (what the journal will hold). During the
        run the count must be clearly above the share (3 sigma of a Poisson count), or one
        unlucky reading among the first 50 would stop a good device; at the end, any excess."""
        bad, n, where = ((n_invalid[0], len(journal), "journaled") if final else
                         (n_invalid[1], len(journal) - measured_at_start, "this session's"))
        allowed = options.max_invalid * n
        if not final:
            allowed += 3.0 * math.sqrt(allowed)
        if n == 0 or (n < INVALID_CHECK_AFTER and not final) or bad <= allowed:
            return
        raise _Stop(f"{bad} of {n} {where} readings are invalid ({100 * bad / n:.1f} %, more than the "
                    f"allowed {100 * options.max_invalid:g} %): check the device, then resume"
                    + (", allowing a larger share to accept them" if final else ""),
                    "invalid_share", bad=bad, n=n, readings=where, share=options.max_invalid, final=final)

    old_handler = None
    if threading.current_thread() is threading.main_thread():
        def on_sigint(signum, frame):
            if runner.stop_requested:
                raise KeyboardInterrupt
            runner.stop_requested = True
            log("acquire: interrupt: stopping after the current sample (Ctrl-C again to stop now)")

        old_handler = signal.signal(signal.SIGINT, on_sigint)

    last_progress = time.monotonic()
    measured_at_start = len(journal)
    state = "stopped"
    refused = False
    try:
        for _ in range(sampler.max_batches):
            if sampler.done:
                break
            b = sampler.batch
            ids = sampler.pending_ids()
            if b == 0:
                order_ids, order_dirs = initial_ids, np.asarray(plan.initial_directions, np.float64)
                if not np.array_equal(np.sort(order_ids), ids):
                    raise JournalError("the plan's initial directions are not the sampler's first batch")
            else:
                o = order_batch(placement, ids, pos, plan.profile)
                order_ids, order_dirs = o.ids, o.directions
            # journaled rows of this batch (a replay), then the rest of its order
            k = 0
            while cursor + k < len(rows) and rows.step[cursor + k] == b:  # ends at the journal's end
                k += 1
            done_ids = row_ids[cursor:cursor + k]
            if np.any(done_ids < 0) or len(np.unique(done_ids)) != k or not np.all(np.isin(done_ids, ids)):
                raise JournalError(f"{journal_path}: rows {cursor}..{cursor + k - 1} are not samples "
                                   f"of batch {b} of this plan (another slicejax version or JAX precision?)")
            values = np.zeros((len(ids), 3))
            where = {int(u): i for i, u in enumerate(ids)}
            for j in range(k):
                values[where[int(done_ids[j])]] = rows.values[cursor + j]
            todo = ~np.isin(order_ids, done_ids)
            if todo.any() and cursor + k < len(rows):
                raise JournalError(f"{journal_path}: batch {b} is incomplete but later rows follow "
                                   f"(row {cursor + k})")
            cursor += k
            res.replayed += k
            t_ids, t_dirs = order_ids[todo], order_dirs[todo]
            rs = int(options.request_size)
            for s in range(0, len(t_ids), rs):
                d = t_dirs[s:s + rs]
                v, flags, still = runner.measure(d)
                journal.append(d, v, b, flags)
                for i, u in enumerate(t_ids[s:s + rs]):
                    values[where[int(u)]] = v[i]
                res.remeasured += int(np.sum(flags == FLAG_REMEASURED))
                n_invalid[0] += len(still)
                n_invalid[1] += len(still)
                for i, first, second in still:
                    res.still_invalid += 1
                    if len(res.invalid_rows) < 100:
                        res.invalid_rows.append({"row": len(journal) - len(d) + i, "direction": d[i].tolist(),
                                                 "first": first, "second": second})
                now = time.monotonic()
                if now - last_progress >= options.progress_interval_s or s + rs >= len(t_ids):
                    last_progress = now
                    got = len(journal) - measured_at_start
                    rate = got / max(now - t0, 1e-9)
                    eta = (plan.n - len(journal)) / rate if rate > 0 else math.inf
                    log(format_line("acquire", len(journal), plan.n, "samples", now - t0, eta,
                                    f"batch {b}, {rate:.2f} samples/s"))
                check_invalid()
                if runner.stop_requested:
                    raise _Stop("interrupted")
            sampler.absorb(ids, values)
            if len(order_dirs):  # an empty batch (no candidate) moves nothing
                pos = axis_positions(pos, order_dirs)[-1]
            res.batches = sampler.batch
        if cursor != len(rows):
            raise JournalError(f"{journal_path}: {len(rows) - cursor} rows beyond the end of the plan")
        if sampler.done:
            check_invalid(final=True)
            state = "complete"
            res.complete = True
            res.exhausted = sampler.exhausted
            if res.exhausted:
                res.exhausted_reason = _exhausted_reason(sampler, journal.rows(), n_invalid[0], plan.n)
                log(f"acquire: {res.exhausted_reason}")
    except _Stop as e:
        res.stopped = str(e.args[0])
        res.advice, res.facts = e.advice, e.facts
        res.interrupted = res.stopped == "interrupted"
    except JournalError as e:
        res.stopped = str(e)
        refused = True
        raise
    finally:
        if old_handler is not None:
            signal.signal(signal.SIGINT, old_handler)
        res.n = len(journal)
        res.measured_now = len(journal) - measured_at_start
        res.device_errors = dict(runner.errors)
        res.retries = runner.retries
        for name in ("clock", "stats"):
            fn = getattr(device, name, None)
            if fn is not None:
                try:
                    val = fn()
                except Exception:  # noqa: BLE001 - optional diagnostics must not mask the result
                    val = None
                if name == "clock":
                    res.device_clock_s = val
                elif val:
                    res.device_stats = val
        if runner.is_open:
            try:
                device.close()
            except Exception:  # noqa: BLE001
                pass
        flags = journal.rows().flag
        res.flags_total = {"remeasured": int(np.sum(flags == FLAG_REMEASURED)),
                           "still_invalid": int(np.sum(flags == FLAG_INVALID))}
        # the offset the decisions used (fixed by the first batch; zeros before it or without one)
        tr = {**plan.transform.to_dict(), "offset": [float(x) for x in np.asarray(sampler.state.offset)]
              if plan.transform.kind != "none" and sampler.batch > 0 else []}
        if refused and not journal.opened:
            journal.release()  # refused before this session wrote anything: the files stay as they were
        else:
            journal.close(state, stop_reason=res.stopped or "", transform=tr,
                          invalid={"remeasured": res.remeasured, "still_invalid": res.still_invalid})
        res.seconds = time.monotonic() - t0
    return res


def _exhausted_reason(sampler: HostSampler, rows, n_invalid: int, n: int) -> str:
    """Why the sampler found no candidate: invalid readings (journaled as 0) or equal
    readings leave it nothing to rank; otherwise the placement holds fewer samples."""
    head = f"no candidate left after {sampler.measured} samples"
    if n_invalid:
        return (f"{head}; {n_invalid} readings were invalid twice (journaled as 0), which leaves the "
                f"sampler too little to rank: check the device")
    if len(rows) and np.all(rows.values == rows.values[0]):
        return (f"{head}; every reading is {rows.values[0].tolist()}, so the sampler has nothing to rank: "
                f"check the device")
    return f"{head}; the placement cannot hold n={n} (choose a smaller n or a denser placement)"
