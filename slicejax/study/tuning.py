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
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["TUNED", "settings", "setting_key", "folds_of", "run_tuning", "choose", "parse_transform", "build",
           "read_journal"]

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


def read_journal(path: Path, keep) -> list[dict]:
    """The cells of a JSONL journal that ``keep`` accepts (a line cut by a kill is dropped:
    that cell is recomputed)."""
    cells = []
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                c = json.loads(line)
            except json.JSONDecodeError:
                continue
            if keep(c):
                cells.append(c)
    return cells


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _fingerprint(cfg, method: str, grid) -> str:
    from slicejax.io.tables import PAPER_TABLE, default_table_path

    d = {"method": method, "grid": [grid.theta_step, grid.phi_step], "stage": "tuning"}
    if method in ("slices", "ref2"):
        tables = [Path(cfg.placement_table) if cfg.placement_table else default_table_path(), PAPER_TABLE]
        d.update(algorithm=cfg.algorithm,
                 tables=[hashlib.sha256(t.read_bytes()).hexdigest()[:16] if t.is_file() else str(t) for t in tables])
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def journaled_cells(cfg, out: Path) -> list[dict]:
    """The tuning cells ``out/tuning.jsonl`` holds for this configuration."""
    from slicejax.grid import Grid
    grid = Grid(cfg.tuning["theta_step"], cfg.tuning["phi_step"], 80.0)
    fp = {m: _fingerprint(cfg, m, grid) for m in cfg.methods if m in TUNED}
    return read_journal(out / "tuning.jsonl", lambda c: c.get("config") == fp.get(c.get("method")))


def run_tuning(cfg, out: Path, sources, progress: bool = True) -> list[dict]:
    """Every (material, method, candidate, tuning scheme) cell not yet in ``out/tuning.jsonl``."""
    from slicejax.baselines.schemes import scheme
    from slicejax.grid import Grid
    from slicejax.io.reference import reference_grid
    from slicejax.methods import SLICE_METHODS
    from slicejax.sampling import BudgetError
    from slicejax.study.placement import git_commit

    tu = cfg.tuning
    grid = Grid(tu["theta_step"], tu["phi_step"], 80.0)
    methods = [m for m in cfg.methods if m in TUNED]
    fp = {m: _fingerprint(cfg, m, grid) for m in methods}
    path = out / "tuning.jsonl"
    cells = journaled_cells(cfg, out)
    done = {(c["material"], c["method"], c["setting"], c["scheme"]) for c in cells}
    commit = git_commit()
    t_start = time.perf_counter()
    with open(path, "a") as fh:
        def put(cell):
            fh.write(json.dumps(cell) + "\n")
            fh.flush()
            cells.append(cell)

        for kind, src in sources:
            todo = [(m, setting_key(s), k) for m in methods for s in settings(m, tu) for k in tu["schemes"]]
            todo = [t for t in todo if (src.name, *t) not in done]
            if not todo:
                continue
            ref = reference_grid(src, grid, progress=False)
            t0 = time.perf_counter()
            for k in tu["schemes"]:
                n = scheme(k).n
                base = {"config": None, "material": src.name, "kind": kind, "scheme": k, "n": n, "commit": commit}
                for method in methods:
                    mine = [s for (m, s, kk) in todo if m == method and kk == k]
                    if not mine:
                        continue
                    if method not in SLICE_METHODS:
                        for key in mine:
                            try:
                                mre = build(cfg, method, src, k, json.loads(key)).score(ref, grid, mre_only=True).mre
                            except ValueError:  # an RBF shape too small to factor: no candidate
                                mre = math.nan
                            put({**base, "config": fp[method], "method": method, "setting": key,
                                 "mre_percent": float(mre)})
                        continue
                    # slices / Ref. [2]: one acquisition per transform, every interpolation on it
                    by_tf: dict = {}
                    for key in mine:
                        s = json.loads(key)
                        by_tf.setdefault((s["transform"], s["rel"]), []).append((key, s))
                    for (tk, rel), group in by_tf.items():
                        try:
                            acq = build(cfg, method, src, k, {"transform": tk, "rel": rel})
                        except BudgetError:
                            acq = None
                        for key, s in group:
                            if acq is None:
                                mre = math.nan
                            else:
                                mre = dataclasses.replace(acq, interp=s["interp"]).score(ref, grid, mre_only=True).mre
                            put({**base, "config": fp[method], "method": method, "setting": key,
                                 "mre_percent": float(mre)})
            if progress:
                _log(f"  tuning {src.name}: {len(todo)} cells ({time.perf_counter() - t0:.1f} s, "
                     f"{time.perf_counter() - t_start:.0f} s so far)")
    return cells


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
