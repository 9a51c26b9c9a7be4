"""Two-fold tuning of every method's free settings, for a fair comparison (``compare``'s
``[tuning]`` section).

Each kind of material (simulated library, measured files) is split into two folds. For each
method with free settings (slices and Ref. [2]: value transform and its offset, interpolation
along slices; RBF: kernel, shape, value transform and its offset) every candidate is scored on
a reduced grid at the tuning budgets; the setting a material is then scored with on the full
grid is the one with the lowest geometric mean MRE over the materials of the *other* fold of
its kind. No material's own error ever chooses its setting.

Folds: materials sorted by name, alternating, a rotated variant (``NAME-rot...``) always in
its base material's fold (a rotation is the same lobes, so splitting them would leak).

Cells go to ``tuning.jsonl`` as they finish, keyed like ``cells.jsonl``; a rerun computes
only what is missing.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from slicejax.study.framework import JournalStore, Study, file_digest, fingerprint, git_commit, run

__all__ = ["TUNED", "settings", "setting_key", "folds_of", "run_tuning", "choose", "parse_transform", "build",
           "TuneTask"]

TUNED = ("slices", "ref2", "rbf")


def parse_transform(s: str) -> tuple[str, float | None]:
    """"none" -> ("none", None); "log:1e-4" -> ("log", 1e-4). Raises ValueError."""
    kind, _, rel = str(s).partition(":")
    if kind == "none" and not rel:
        return "none", None
    if kind == "log":
        r = float(rel) if rel else float("nan")
        if math.isfinite(r) and r > 0:
            return "log", r
    raise ValueError(f"transform candidate {s!r}: expected 'none' or 'log:REL' with REL > 0")


def settings(method: str, tuning: dict) -> list[dict]:
    """The candidate settings of a method, from the ``[tuning]`` section."""
    if method in ("slices", "ref2"):
        out = []
        for t in tuning["transform"]:
            kind, rel = parse_transform(t)
            for interp in tuning["interp"]:
                out.append({"interp": interp, "transform": kind, "rel": rel})
        return out
    if method == "rbf":
        out = []
        for t in tuning["rbf_transform"]:
            kind, rel = parse_transform(t)
            for kernel in tuning["rbf_kernel"]:
                for shape in tuning["rbf_shape"]:
                    out.append({"kernel": kernel, "shape": float(shape), "transform": kind,
                                **({"log_delta": rel} if kind == "log" else {})})
        return out
    return [{}]


def setting_key(setting: dict) -> str:
    return json.dumps(setting, sort_keys=True)


def _base(name: str) -> str:
    return name.split("-rot")[0]


def folds_of(names, n_folds: int = 2) -> dict[str, int]:
    """Fold of each material name (module docstring)."""
    bases = sorted({_base(n) for n in names})
    fb = {b: i % n_folds for i, b in enumerate(bases)}
    return {n: fb[_base(n)] for n in names}


def build(cfg, method: str, src, k: int, setting: dict):
    """The method (:mod:`slicejax.methods`) of a comparison cell (``cfg``: a CompareConfig)
    built from a simulated acquisition of scheme k's budget on ``src``: slices on the study's
    placement table and Algorithm 1 parameters, the baselines on scheme k itself. Raises
    BudgetError when n < n0 of the placement."""
    from slicejax.baselines.schemes import scheme
    from slicejax.methods import SLICE_METHODS, build_method

    study = ({"placement_table": cfg.placement_table, "algorithm": cfg.algorithm} if method in SLICE_METHODS
             else {"scheme": k})
    return build_method(method, src.brdf, scheme(k).n, **study, **setting)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _fingerprint(cfg, method: str, grid) -> str:
    from slicejax.io.tables import PAPER_TABLE, default_table_path

    d = {"method": method, "grid": [grid.theta_step, grid.phi_step], "stage": "tuning"}
    if method in ("slices", "ref2"):
        tables = [Path(cfg.placement_table) if cfg.placement_table else default_table_path(), PAPER_TABLE]
        d.update(algorithm=cfg.algorithm, tables=[file_digest(t) for t in tables])
    return fingerprint(d)


def journaled_cells(cfg, out: Path) -> list[dict]:
    """The tuning cells ``out/tuning.jsonl`` holds for this configuration."""
    from slicejax.grid import Grid
    from slicejax.io.study_store import read_journal

    grid = Grid(cfg.tuning["theta_step"], cfg.tuning["phi_step"], 80.0)
    fp = {m: _fingerprint(cfg, m, grid) for m in cfg.methods if m in TUNED}
    return read_journal(out / "tuning.jsonl", lambda c: c.get("config") == fp.get(c.get("method")))


class TuneTask(NamedTuple):
    """One unit of tuning work on a material at a tuning scheme: one candidate of a method
    without an acquisition of its own (RBF, barycentric), or for slices / Ref. [2] one
    acquisition per value transform with every interpolation of ``settings`` scored on it."""

    source: int
    material: str
    kind: str
    scheme: int
    method: str
    settings: tuple[str, ...]  # setting keys (:func:`setting_key`)
    last: bool = False  # the material's last task (its progress line follows)
    todo: int = 0  # the material's cells left (for that line)

    @property
    def record_keys(self) -> tuple:
        return tuple((self.material, self.method, s, self.scheme) for s in self.settings)


def _record_key(c: dict) -> tuple:
    return (c["material"], c["method"], c["setting"], c["scheme"])


def _plan(cfg, sources, done) -> list[TuneTask]:
    """The tuning tasks left, material by material, scheme by scheme, method by method."""
    from slicejax.methods import SLICE_METHODS

    tu = cfg.tuning
    methods = [m for m in cfg.methods if m in TUNED]
    tasks = []
    for i, (kind, src) in enumerate(sources):
        todo = [(m, setting_key(s), k) for m in methods for s in settings(m, tu) for k in tu["schemes"]]
        todo = [t for t in todo if (src.name, *t) not in done]
        mine_tasks = []
        for k in tu["schemes"]:
            for method in methods:
                mine = [s for (m, s, kk) in todo if m == method and kk == k]
                if method not in SLICE_METHODS:
                    mine_tasks += [TuneTask(i, src.name, kind, k, method, (key,)) for key in mine]
                    continue
                by_tf: dict = {}
                for key in mine:
                    st = json.loads(key)
                    by_tf.setdefault((st["transform"], st["rel"]), []).append(key)
                mine_tasks += [TuneTask(i, src.name, kind, k, method, tuple(g)) for g in by_tf.values()]
        if mine_tasks:
            mine_tasks[-1] = mine_tasks[-1]._replace(last=True, todo=len(todo))
        tasks += mine_tasks
    return tasks


class _Tuner:
    """The compute function of the tuning tasks (the material's reference on the tuning grid
    kept while its tasks come)."""

    def __init__(self, cfg, sources, grid, fp: dict, commit: str):
        self.cfg, self.sources, self.grid, self.fp, self.commit = cfg, sources, grid, fp, commit
        self._ref = None
        self.t_material = time.perf_counter()

    def __call__(self, t: TuneTask) -> list[dict]:
        from slicejax.baselines.schemes import scheme
        from slicejax.io.reference import reference_grid
        from slicejax.methods import SLICE_METHODS
        from slicejax.sampling import BudgetError

        cfg, src = self.cfg, self.sources[t.source][1]
        if self._ref is None or self._ref[0] != t.source:
            self._ref = None
            self._ref = (t.source, reference_grid(src, self.grid, progress=False))
            self.t_material = time.perf_counter()
        ref, grid = self._ref[1], self.grid
        base = {"config": None, "material": src.name, "kind": t.kind, "scheme": t.scheme, "n": scheme(t.scheme).n,
                "commit": self.commit}
        out = []

        def put(key, mre):
            out.append({**base, "config": self.fp[t.method], "method": t.method, "setting": key,
                        "mre_percent": float(mre)})

        if t.method not in SLICE_METHODS:
            for key in t.settings:
                try:
                    mre = build(cfg, t.method, src, t.scheme, json.loads(key)).score(ref, grid, mre_only=True).mre
                except ValueError:  # an RBF shape too small to factor: no candidate
                    mre = math.nan
                put(key, mre)
            return out
        # slices / Ref. [2]: one acquisition per transform, every interpolation on it
        s0 = json.loads(t.settings[0])
        try:
            acq = build(cfg, t.method, src, t.scheme, {"transform": s0["transform"], "rel": s0["rel"]})
        except BudgetError:
            acq = None
        for key in t.settings:
            interp = json.loads(key)["interp"]
            put(key, math.nan if acq is None else
                dataclasses.replace(acq, interp=interp).score(ref, grid, mre_only=True).mre)
        return out


def run_tuning(cfg, out: Path, sources, progress: bool = True) -> list[dict]:
    """Every (material, method, candidate, tuning scheme) cell not yet in ``out/tuning.jsonl``."""
    from slicejax.grid import Grid

    tu = cfg.tuning
    grid = Grid(tu["theta_step"], tu["phi_step"], 80.0)
    fp = {m: _fingerprint(cfg, m, grid) for m in cfg.methods if m in TUNED}
    store = JournalStore(out / "tuning.jsonl", lambda c: c.get("config") == fp.get(c.get("method")), _record_key)
    done = {_record_key(c) for c in store.records}
    tuner = _Tuner(cfg, sources, grid, fp, git_commit())
    t_start = time.perf_counter()

    def line(t: TuneTask, _) -> str | None:
        if not t.last:
            return None
        now = time.perf_counter()
        return (f"  tuning {t.material}: {t.todo} cells ({now - tuner.t_material:.1f} s, "
                f"{now - t_start:.0f} s so far)")

    study = Study(name="tuning", tasks=_plan(cfg, sources, done), compute=tuner,
                  cells=lambda t: len(t.settings), line=line)
    run(study, store, quiet=not progress)
    return store.records


def _score(cells, method, names, schemes) -> dict[str, float]:
    """Geometric mean MRE of each candidate of ``method`` over (material in names, scheme);
    a candidate missing or non-finite on any case scores inf."""
    by: dict = {}
    for c in cells:
        if c["method"] == method and c["material"] in names and c["scheme"] in schemes:
            by.setdefault(c["setting"], {})[(c["material"], c["scheme"])] = c["mre_percent"]
    need = len(names) * len(schemes)
    out = {}
    for key, v in by.items():
        x = np.array(list(v.values()), float)
        ok = len(v) == need and np.all(np.isfinite(x)) and np.all(x > 0)
        out[key] = float(np.exp(np.log(x).mean())) if ok else math.inf
    return out


def choose(cfg, cells, kinds: dict[str, str]) -> dict:
    """For each kind and fold, each tuned method's setting chosen on the other fold(s):
    {kind: {fold: {method: {"setting": dict, "score": gm, "tuned_on": [names], "scores": {...}}}}}."""
    tu = cfg.tuning
    out: dict = {}
    for kind in sorted(set(kinds.values())):
        names = sorted(m for m, k in kinds.items() if k == kind)
        fold = folds_of(names, tu["folds"])
        out[kind] = {}
        for f in range(tu["folds"]):
            train = [m for m in names if fold[m] != f]
            out[kind][f] = {"test": [m for m in names if fold[m] == f]}
            for method in (m for m in cfg.methods if m in TUNED):
                sc = _score(cells, method, train, tu["schemes"])
                if not sc:
                    continue
                best = min(sc, key=lambda k: (sc[k], k))
                if not math.isfinite(sc[best]):  # no candidate scored on every tuning case
                    _log(f"  note: {kind} fold {f}: no {method} candidate has a finite score on the "
                         f"other fold; the configuration's setting is used")
                    continue
                out[kind][f][method] = {"setting": json.loads(best), "score": sc[best], "tuned_on": train,
                                        "scores": dict(sorted(sc.items(), key=lambda kv: kv[1]))}
    return out
