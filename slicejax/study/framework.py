"""One way to run a study: tasks, a results store keyed by the configuration, provenance,
executors (in-process or on a dask.distributed cluster) and progress.

A study is a list of *tasks*, each with a stable ``key``, and a ``compute`` function that
turns a task into a result. It must depend only on the configuration and the task, so the
in-process executor and a Dask worker give the same numbers bit for bit, and a resumed study
computes exactly what an uninterrupted one would. The *store* says which tasks are done and
keeps the results as they arrive: the placement study's ``results.h5`` (rewritten after each
task) or a JSONL journal (:class:`JournalStore`: one line per record, appended), formats in
:mod:`slicejax.io.study_store`. :func:`run` asks the store what is left, computes it with an
executor, hands every result to the store the moment it arrives, and reports progress.

To move a study onto it: make its unit of work a task (a NamedTuple, or anything hashable
with a ``key``), give :class:`Study` its compute function (module level, so Dask can send it),
and open a store keyed by the configuration's fingerprint; ``docs/architecture.md`` ("to add a
study") lists the files.
"""

from __future__ import annotations

import hashlib
import json
import os
import shlex
import subprocess
import time
from collections.abc import Callable, Hashable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import slicejax
from slicejax.errors import ConfigError, OneLineError

__all__ = ["Study", "Store", "JournalStore", "Executor", "LocalExecutor", "DaskExecutor", "executor",
           "SchedulerError", "StudyProgress", "RunSummary", "run", "fingerprint", "git_commit", "cpu_name",
           "runtime_attrs", "command_line", "file_digest", "add_commit", "adopt_x64", "remote_x64"]

ROOT = Path(slicejax.__file__).resolve().parents[1]


class SchedulerError(ConfigError, OneLineError):
    """A Dask scheduler cannot be used (dask.distributed missing, or no connection)."""


# --------------------------------------------------------------------------- provenance


def git_commit() -> str:
    """The repository's HEAD commit, with ``-dirty`` when tracked files differ from it;
    ``unknown`` outside a git checkout."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True, timeout=10)
        if head.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=10)
        return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def cpu_name() -> str:
    """The CPU model and core count ("Intel(R) ... x 16")."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{line.split(':', 1)[1].strip()} x {os.cpu_count()}"
    except OSError:
        pass
    import platform

    return f"{platform.processor() or platform.machine()} x {os.cpu_count()}"


def runtime_attrs() -> dict:
    """What computed a study's numbers: versions, precision, commit, backend and device."""
    import jax

    dev = jax.devices()[0]
    return {"slicejax_version": slicejax.__version__, "jax_version": jax.__version__,
            "x64": bool(jax.config.jax_enable_x64), "git_commit": git_commit(),
            "backend": jax.default_backend(),
            "device": cpu_name() if dev.platform == "cpu" else str(dev.device_kind)}


def adopt_x64(x64: bool | None) -> None:
    """Take the submitting process's float64 setting (a fresh Dask worker computes in the same
    precision as the study's process); None keeps this process's."""
    import jax

    if x64 is not None and bool(jax.config.jax_enable_x64) != bool(x64):
        jax.config.update("jax_enable_x64", bool(x64))


def remote_x64(runner) -> bool | None:
    """What :func:`adopt_x64` is given on the workers: this process's setting for a remote
    executor, None in-process."""
    import jax

    return bool(jax.config.jax_enable_x64) if runner.remote else None


def add_commit(previous: str | None, commit: str) -> str | None:
    """The space-separated list of commits that computed a store's results once ``commit``
    adds to them (None while only one did)."""
    if previous and commit not in str(previous).split():
        return f"{previous} {commit}"
    return None


def command_line(args) -> str:
    """The study command as typed (``args.argv``, set by the study CLI)."""
    argv = getattr(args, "argv", None)
    return "python -m slicejax.study " + " ".join(shlex.quote(a) for a in (argv or [args.command]))


def fingerprint(data) -> str:
    """16 hex digits of the SHA-256 of ``data`` as sorted-key JSON: a configuration's identity."""
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def file_digest(path) -> str:
    """16 hex digits of a file's SHA-256, or the path itself when there is no such file (a
    fallback that is part of an identity, e.g. the paper's table)."""
    p = Path(path)
    return hashlib.sha256(p.read_bytes()).hexdigest()[:16] if p.is_file() else str(p)


# --------------------------------------------------------------------------- tasks and stores


@dataclass
class Study:
    """What :func:`run` needs to know of a study.

    Attributes:
        name: the progress line's name.
        tasks: every task, in the order to compute them.
        compute: ``task -> result``; pure in (configuration, task). Module-level (or a
            ``functools.partial`` of one) so a Dask worker can receive it.
        cells: units of the progress count in a task (default 1).
        weight: relative cost of a task, for the time-left estimate (default its cells).
        label: the progress note after a task, from its result.
        line: a line of its own printed after a task (a per-result report), or None.
        unit: what the progress count counts.
    """

    name: str
    tasks: Sequence
    compute: Callable[[Any], Any]
    cells: Callable[[Any], int] = lambda task: 1
    weight: Callable[[Any], float] | None = None
    label: Callable[[Any, Any], str] | None = None
    line: Callable[[Any, Any], str | None] | None = None
    unit: str = "cells"


class Store(Protocol):
    """Where a study's results live: which tasks are done, and taking each new result."""

    def done(self, task) -> bool: ...

    def begin(self, todo: Sequence) -> None:
        """Called once before the first task (with the tasks left; maybe none)."""

    def put(self, task, result) -> None:
        """Keep one task's result (durably, before the next task is handed out)."""

    def close(self) -> None: ...


class JournalStore:
    """A store of records in a JSONL journal (:class:`slicejax.io.study_store.JsonlJournal`).

    Args:
        path: the journal.
        keep: which records of the file belong to this study (its fingerprint).
        key: a record's key; a task is done when kept records have all its keys.
        stamp: fields added to every record put (e.g. ``config`` and ``commit``).
    """

    def __init__(self, path, keep: Callable[[dict], bool], key: Callable[[dict], Hashable],
                 stamp: dict | Callable[[dict], dict] | None = None):
        from slicejax.io.study_store import read_journal

        self.path = Path(path)
        self.records: list[dict] = read_journal(self.path, keep)
        self._key = key
        self._keys = {key(r) for r in self.records}
        self._stamp = stamp
        self._journal = None

    def has(self, key: Hashable) -> bool:
        return key in self._keys

    def done(self, task) -> bool:
        """Every record of the task is journaled (``task.record_keys``, else ``(task.key,)``)."""
        return all(k in self._keys for k in getattr(task, "record_keys", None) or (task.key,))

    def begin(self, todo: Sequence) -> None:
        from slicejax.io.study_store import JsonlJournal

        self._journal = JsonlJournal(self.path).__enter__()

    def put(self, task, result) -> None:
        """``result``: one record or a list of them."""
        for rec in [result] if isinstance(result, dict) else result:
            if self._stamp is not None:
                rec.update(self._stamp(rec) if callable(self._stamp) else self._stamp)
            self._journal.put(rec)
            self.records.append(rec)
            self._keys.add(self._key(rec))

    def close(self) -> None:
        if self._journal is not None:
            self._journal.close()
            self._journal = None


# --------------------------------------------------------------------------- executors


class Executor(Protocol):
    """Computes tasks; yields ``(task, result)`` as each finishes (any order). A remote one
    sums its workers' CPU seconds of the tasks yielded in ``cpu_seconds``."""

    remote: bool

    def map(self, fn: Callable, tasks: Sequence) -> Iterator[tuple[Any, Any]]: ...


class LocalExecutor:
    """In this process, one task after another, in order."""

    remote = False

    def map(self, fn: Callable, tasks: Sequence) -> Iterator[tuple[Any, Any]]:
        for t in tasks:
            result = fn(t)
            _release_compiled()
            yield t, result


class DaskExecutor:
    """On a dask.distributed cluster: every task submitted at once, earlier tasks first
    (priority), results taken as they finish. Workers compute the same function on the same
    inputs, so they give the in-process numbers bit for bit (same machine type and library
    versions assumed). A worker is best run with one thread; scale with worker processes.

    Args:
        scheduler: an address ("tcp://host:8786") or a ``distributed.Client``.
    """

    remote = True

    def __init__(self, scheduler):
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise SchedulerError(f"{scheduler}: needs dask.distributed: pip install 'slicejax[cluster]'") from None
        self.scheduler = scheduler
        self.cpu_seconds = 0.0

    def map(self, fn: Callable, tasks: Sequence) -> Iterator[tuple[Any, Any]]:
        from distributed import Client, as_completed

        own = not hasattr(self.scheduler, "submit")
        try:
            client = Client(self.scheduler, timeout="30s") if own else self.scheduler
        except (OSError, TimeoutError, ValueError) as e:
            raise SchedulerError(f"{self.scheduler}: cannot connect ({e})") from None
        futs: dict = {}
        try:
            self.cpu_seconds = 0.0
            futs = {client.submit(_timed, fn, t, pure=False, priority=-i): t for i, t in enumerate(tasks)}
            for fut in as_completed(list(futs)):
                result, cpu = fut.result()
                self.cpu_seconds += cpu
                yield futs[fut], result
                fut.release()
        finally:
            left = [f for f in futs if not f.done()]
            if left:  # a failed task or a closed generator: stop what still runs
                client.cancel(left)
            if own:
                client.close()


def _timed(fn: Callable, task) -> tuple[Any, float]:
    """``fn(task)`` and the worker process's CPU seconds it took."""
    c0 = time.process_time()
    result = fn(task)
    cpu = time.process_time() - c0
    _release_compiled()
    return result, cpu


def _release_compiled() -> None:
    """Between tasks: a study compiles a program per shape, and a process holding too many
    ends at the kernel's memory-mapping limit (:func:`slicejax.io.compiled.release_compiled`)."""
    from slicejax.io.compiled import release_compiled

    release_compiled()


def executor(scheduler=None) -> Executor:
    """The in-process executor (None) or a Dask one (an address or a Client)."""
    return LocalExecutor() if scheduler is None else DaskExecutor(scheduler)


# --------------------------------------------------------------------------- progress and run


class StudyProgress:
    """A study's progress line (:mod:`slicejax.io.progress`): cells done of all, the time left
    from the tasks' weights (a resumed study's earlier tasks do not count), the last task's
    label as the note."""

    def __init__(self, study: Study, done: Callable[[Any], bool], quiet: bool, total_cells: int | None = None,
                 done_cells: int | None = None):
        from slicejax.io.progress import Progress

        weight = study.weight or (lambda t: float(study.cells(t)))
        self.weights = {t: weight(t) for t in study.tasks}
        self.tw = max(sum(self.weights.values()), 1e-9)
        self.dw = sum(w for t, w in self.weights.items() if done(t))
        if total_cells is None:
            total_cells = sum(study.cells(t) for t in study.tasks)
        if done_cells is None:
            done_cells = sum(study.cells(t) for t in study.tasks if done(t))
        self.study = study
        self.bar = Progress(study.name, total_cells, unit=study.unit, quiet=quiet, initial=done_cells,
                            initial_work=self.dw / self.tw)

    def update(self, task, result) -> None:
        s = self.study
        if s.line is not None:
            text = s.line(task, result)
            if text:
                self.bar.write(text)
        self.dw += self.weights.get(task, 0.0)
        self.bar.work(self.dw / self.tw)
        self.bar.update(s.cells(task), note=s.label(task, result) if s.label else None)

    def close(self) -> None:
        self.bar.close()


@dataclass
class RunSummary:
    """What :func:`run` did: tasks run, tasks left before the run (``stop_after`` not
    counted), wall seconds, and CPU seconds (this process's, or with a remote executor its
    workers' for the tasks run)."""

    tasks_run: int
    tasks_left: int
    seconds: float
    cpu_seconds: float


def run(study: Study, store: Store, runner: Executor | None = None, *, quiet: bool = False,
        progress: StudyProgress | None = None, stop_after: int | None = None,
        on_result: Callable[[Any, Any], None] | None = None, begin: bool = True) -> RunSummary:
    """Compute the tasks of ``study`` the store does not hold and put each result into it.

    Args:
        study: the tasks and how to compute one.
        store: what is done; takes every result the moment it arrives.
        runner: the executor (default in-process).
        quiet: no progress line.
        progress: a progress line of the caller's (default :class:`StudyProgress`).
        stop_after: compute at most this many tasks (tests simulate an interruption).
        on_result: called with (task, result) after the store has it.
        begin: call ``store.begin`` (False: the caller has).
    """
    runner = runner or LocalExecutor()
    todo = [t for t in study.tasks if not store.done(t)]
    n_left = len(todo)
    if stop_after is not None:
        todo = todo[:stop_after]
    prog = progress
    results = None
    try:
        if begin:
            store.begin(todo)
        prog = prog or StudyProgress(study, store.done, quiet or not todo)
        t0, c0 = time.perf_counter(), time.process_time()
        n_run = 0
        results = runner.map(study.compute, todo)
        for task, result in results:
            store.put(task, result)
            n_run += 1
            prog.update(task, result)
            if on_result is not None:
                on_result(task, result)
    finally:
        if results is not None and hasattr(results, "close"):
            results.close()  # a generator's finally (a Dask client, its futures) runs now, not at GC
        if prog is not None:
            prog.close()
        store.close()
    cpu = runner.cpu_seconds if runner.remote else time.process_time() - c0
    return RunSummary(n_run, n_left, time.perf_counter() - t0, cpu)

