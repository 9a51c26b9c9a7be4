"""The placement optimiser study (issue 17): ``python -m slicejax.study optimise``.

For each budget and azimuthal step a_s, start from the elevations of the placement table's
row for that budget (the paper's Table 1 by default) and move the interior elevations to
minimise the mean over training materials of log MRE on a seeded grid subset
(:func:`slicejax.optimise.minimise_placement`, an Optimistix minimiser over logits of the
elevation intervals, so the elevations stay increasing; ``[placement] free`` may add phi_0
and theta_max, and ``[algorithm] k_search`` tries other k at the result; docs/optimise.md).
All materials are batched by ``jax.vmap`` in one objective, the left-out one weighted 0.
The objective holds the sampler's selection fixed; every round re-runs the acquisition at
the new elevations to refresh it, and
the round with the best refreshed objective is kept (round 0 is the start, so the result is
never worse than the start on the training materials).

Leave-one-out: a cell (budget, a_s, left-out material) trains on the other materials and
scores the left-out one on the evaluation grid (``slicejax.pipeline.grid_mre``), both at the
start and at the optimised placement; a cell with no left-out material trains on all of them
and gives the placement of the output table. The cells are the tasks of a
:mod:`slicejax.study.framework` study (in-process, or on a dask.distributed cluster with
``--scheduler``), journaled to ``cells.jsonl`` as they finish, keyed by the configuration's
fingerprint (``run.json``), so a rerun computes only the missing cells; ``table1.csv``,
``results.md`` and the figures are written from the journal.
"""

from __future__ import annotations

import functools
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from slicejax.errors import Advised, ConfigError
from slicejax.io.files import atomic_path, atomic_write

__all__ = ["OptimiseConfig", "OptCell", "load_config", "cells", "compute_cell", "run_cell", "read_cells", "run_study",
           "write_report", "register", "output_folder", "DEFAULT_CONFIG", "QUICK_CONFIG", "DEFAULT_OUT", "QUICK_OUT"]

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CONFIG = ROOT / "configs" / "optimise.toml"
QUICK_CONFIG = ROOT / "configs" / "optimise-quick.toml"
DEFAULT_OUT = "studies/optimise"
QUICK_OUT = "studies/optimise-quick"
CELLS = "cells.jsonl"
RUN = "run.json"


class OptimiseConfigError(ConfigError):
    """A bad optimise-study configuration (one line)."""


class OutFolderError(Advised, OptimiseConfigError):
    """An output folder whose cells this configuration cannot resume (advice "discard": fact
    ``out``, the folder, and ``holds``, what it holds); the CLI names its options."""


@dataclass(frozen=True)
class OptimiseConfig:
    """One optimiser study.

    budgets: sample budgets; each starts from its placement-table row.
    a_s: azimuthal steps tried for every budget, besides the table row's own.
    table: the starting placement table ("" = the default Table 1).
    materials: library names (leave-one-out over all of them).
    k, p1, p2: Algorithm 1's parameters.
    n_points, seed: the objective's grid subset; interp, transform, transform_rel: the method.
    solver, steps, rounds, rtol, atol: the minimiser, its steps per round and the rounds
        (acquisitions re-run at the new elevations in between).
    min_gap: the smallest elevation interval (degrees); resolution: elevations are rounded
        to it after each round (what the table records reproduces the run).
    theta_step, phi_step: the grid the left-out material is scored on (2, 2 = full grid).
    free: the placement's continuous variables the minimiser moves (slicejax.optimise
        FREE_VARIABLES: "elevations", "phi_0", "theta_max").
    theta_max_range: the open interval theta_max stays in when it is free (degrees).
    k_search: Algorithm 1 fractions k tried (besides k) at the optimised placement, the best
        on the training objective kept (k changes counts: no gradient).
    """

    name: str
    description: str
    budgets: tuple[int, ...]
    a_s: tuple[float, ...]
    theta_max: float = 80.0
    min_step: float = 0.5
    table: str = ""
    materials: tuple[str, ...] = ()
    k: float = 0.9
    p1: int = 5
    p2: int = 5
    n_points: int = 2000
    seed: int = 2017
    interp: str = "pchip"
    transform: str = "log"
    transform_rel: float = 1e-4
    solver: str = "bfgs"
    steps: int = 10
    rounds: int = 3
    rtol: float = 1e-4
    atol: float = 1e-6
    min_gap: float = 2.0
    resolution: float = 0.01
    theta_step: float = 2.0
    phi_step: float = 2.0
    free: tuple[str, ...] = ("elevations",)
    theta_max_range: tuple[float, float] = (70.0, 89.0)
    k_search: tuple[float, ...] = ()

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("budgets", "a_s", "materials", *_LATER):
            d[k] = list(d[k])
        for k, v in _LATER.items():  # left out at their defaults: older studies keep their fingerprints
            if d[k] == list(v):
                del d[k]
        return d

    def fingerprint(self) -> str:
        """What the cells depend on (name and description excluded)."""
        from slicejax.study.framework import fingerprint

        d = self.to_dict()
        del d["name"], d["description"]
        return fingerprint(d)

    def grid(self):
        from slicejax.grid import Grid

        return Grid(self.theta_step, self.phi_step, self.theta_max)

    def algo(self):
        from slicejax.pipeline import check_algorithm

        return check_algorithm(self.k, self.p1, self.p2)

    def spec(self):
        from slicejax.transform import TransformSpec

        return TransformSpec(self.transform, self.transform_rel)


# options added after studies were run, left out of the fingerprint at their defaults so those studies resume
_LATER = {"free": ("elevations",), "theta_max_range": (70.0, 89.0), "k_search": ()}

_SECTIONS = {
    "placement": {"a_s": "a_s", "theta_max": "theta_max", "min_step": "min_step", "table": "table",
                  "free": "free", "theta_max_range": "theta_max_range"},
    "budgets": {"n": "budgets"},
    "materials": {"names": "materials"},
    "algorithm": {"k": "k", "p1": "p1", "p2": "p2", "k_search": "k_search"},
    "objective": {"n_points": "n_points", "seed": "seed", "interp": "interp", "transform": "transform",
                  "transform_rel": "transform_rel"},
    "optimiser": {"solver": "solver", "steps": "steps", "rounds": "rounds", "rtol": "rtol", "atol": "atol",
                  "min_gap": "min_gap", "resolution": "resolution"},
    "evaluation": {"theta_step": "theta_step", "phi_step": "phi_step"},
}


def load_config(path) -> OptimiseConfig:
    """Read and check a study TOML; errors name the file and the key."""
    from slicejax.io.schema import read_toml

    path = Path(path)
    data = read_toml(path, "an optimise study TOML file", error=OptimiseConfigError)

    def fail(msg):
        raise OptimiseConfigError(f"{path}: {msg}")

    kw: dict = {"name": data.get("name", path.stem), "description": data.get("description", "")}
    for sect, keys in _SECTIONS.items():
        got = data.get(sect, {})
        if not isinstance(got, dict):
            fail(f"[{sect}] must be a table")
        for k in got:
            if k not in keys:
                fail(f"[{sect}] {k}: unknown key (known: {', '.join(keys)})")
        for k, field in keys.items():
            if k in got:
                kw[field] = got[k]
    for k in ("budgets", "a_s", "materials"):
        v = kw.get(k, [])
        if not isinstance(v, list) or (k != "a_s" and not v):
            fail(f"{k}: must be a non-empty list")
        kw[k] = tuple(v)
    if any(not isinstance(b, int) or b < 1 for b in kw["budgets"]) or list(kw["budgets"]) != sorted(set(kw["budgets"])):
        fail("[budgets] n: positive integers, increasing")
    if any(not isinstance(a, (int, float)) or not 0 < a <= 360 or (360 / a) % 1 for a in kw["a_s"]):
        fail("[placement] a_s: degrees dividing 360")
    kw["a_s"] = tuple(float(a) for a in kw["a_s"])
    from slicejax.optimise import FREE_VARIABLES

    free = kw.get("free", ["elevations"])
    if (not isinstance(free, list) or not free or any(v not in FREE_VARIABLES for v in free)
            or len(set(free)) < len(free)):
        fail(f"[placement] free = {free!r}: a non-empty list of distinct names from {list(FREE_VARIABLES)}")
    kw["free"] = tuple(v for v in FREE_VARIABLES if v in free)
    rng = kw.get("theta_max_range", [70.0, 89.0])
    if not isinstance(rng, list) or len(rng) != 2 or not all(isinstance(v, (int, float)) for v in rng) or \
            not 0 < rng[0] < kw.get("theta_max", 80.0) < rng[1] < 90:
        fail(f"[placement] theta_max_range = {rng!r}: [lo, hi] degrees with 0 < lo < theta_max < hi < 90")
    kw["theta_max_range"] = (float(rng[0]), float(rng[1]))
    ks = kw.get("k_search", [])
    if not isinstance(ks, list) or any(isinstance(k, bool) or not isinstance(k, (int, float)) or not 0 < k <= 1
                                       for k in ks):
        fail(f"[algorithm] k_search = {ks!r}: a list of fractions in (0, 1]")
    kw["k_search"] = tuple(float(k) for k in ks)
    cfg = OptimiseConfig(**kw)
    if cfg.interp not in ("linear", "pchip"):
        fail(f"[objective] interp = {cfg.interp!r}: linear or pchip")
    if cfg.solver not in ("bfgs", "nonlinear-cg"):
        fail(f"[optimiser] solver = {cfg.solver!r}: bfgs or nonlinear-cg")
    if cfg.steps < 1 or cfg.rounds < 0 or cfg.n_points < 1:
        fail("steps >= 1, rounds >= 0 and n_points >= 1")
    if not 0 < cfg.resolution <= cfg.min_gap:
        fail("[optimiser] resolution must be in (0, min_gap]")
    try:
        cfg.spec(), cfg.algo(), cfg.grid()
    except (ValueError, ConfigError) as e:
        fail(str(e))
    return cfg


# --------------------------------------------------------------------------- cells


def _cell_key(budget: int, a_s: float, left_out: str) -> str:
    return f"{budget}/{a_s:g}/{left_out or '-'}"


class OptCell(NamedTuple):
    """One cell, the study's task: a budget and a_s, trained on every material but
    ``left_out`` ("" = trained on all, the output table's placement)."""

    budget: int
    a_s: float
    left_out: str

    @property
    def key(self) -> str:
        return _cell_key(self.budget, self.a_s, self.left_out)


def cells(cfg: OptimiseConfig) -> list[OptCell]:
    """The cells in run order: budget, a_s, then the all-material cell before the left-out
    ones."""
    from slicejax.io.tables import table_placement

    out = []
    for b in cfg.budgets:
        own = table_placement(b, cfg.table or None, cfg.theta_max, cfg.min_step)[0].a_s
        for a in sorted({float(own), *cfg.a_s}):
            out += [OptCell(b, a, m) for m in ("", *cfg.materials)]
    return out


class _Context:
    """Materials, the objective's subset points, and evaluation references (per process)."""

    def __init__(self, cfg: OptimiseConfig):
        from slicejax.grid import FULL_GRID, subset_points

        self.cfg = cfg
        self.q = subset_points(FULL_GRID, cfg.n_points, cfg.seed)
        self._src: dict = {}
        self._ref: dict = {}
        self._qref: dict = {}

    def qref(self, name: str):
        """The material's values at the objective's subset points."""
        if name not in self._qref:
            import jax
            import jax.numpy as jnp

            self._qref[name] = jax.vmap(self.brdf(name))(jnp.deg2rad(jnp.asarray(self.q)))
        return self._qref[name]

    def brdf(self, name: str):
        if name not in self._src:
            from slicejax.io.sources import resolve

            self._src[name] = resolve(material=name)
        return self._src[name].brdf

    def ref(self, name: str):
        if name not in self._ref:
            from slicejax.io.reference import reference_grid

            self.brdf(name)
            self._ref = {name: reference_grid(self._src[name], self.cfg.grid(), progress=False)}
        return self._ref[name]


def _placement(cfg: OptimiseConfig, elev, a_s: float, phi_0: float = 0.0):
    from slicejax.slices import Placement

    return Placement.from_elevations([float(e) for e in elev], a_s, phi_0=float(phi_0), theta_max=float(elev[-1]),
                                     min_step=cfg.min_step)


def _acquire(ctx: _Context, pl, n: int, name: str, k: float):
    from slicejax import pipeline

    algo = pipeline.check_algorithm(k, ctx.cfg.p1, ctx.cfg.p2)
    s = pipeline.simulate(ctx.brdf(name), n, pl, algo, ctx.cfg.spec())
    return s, pipeline.value_transform(ctx.cfg.spec(), s)


def _objective(ctx: _Context, pl, n: int, k: float):
    """The objective of every material at a fresh acquisition with placement pl: the
    PlacementObjective and the materials' batch (selections padded to n, so that the shapes
    and the compiled minimiser stay the same across rounds and left-out materials)."""
    from slicejax import pipeline
    from slicejax.optimise import PlacementObjective, stack_materials

    cfg = ctx.cfg
    po = PlacementObjective(pipeline.structure_for(pl), ctx.q, cfg.interp, cfg.free, cfg.transform)
    recs = []
    for name in cfg.materials:
        s, tf = _acquire(ctx, pl, n, name, k)
        recs.append(po.material(ctx.brdf(name), s.measured, tf, ctx.qref(name), length=n))
    return po, stack_materials(recs)


def _train(po, batch, x, w) -> tuple[float, list[float]]:
    """(mean log MRE over the training materials, their MREs %) at variables x."""
    from slicejax.optimise import weighted_values

    v = np.asarray(weighted_values(po, batch, x), np.float64)[w > 0]
    mres = [float(m) for m in v]
    return float(np.mean(np.log(mres))), mres


def _score(ctx: _Context, pl, n: int, name: str, k: float) -> float:
    from slicejax import pipeline

    # a free theta_max may leave the grid's: grid thetas above it take the value at theta_max
    s, tf = _acquire(ctx, pl, n, name, k)
    mre, _ = pipeline.grid_mre(pl, s.measured, s.values, ctx.ref(name), ctx.cfg.grid(), ctx.cfg.interp, tf)
    return float(mre)


def _rounded(v, resolution: float):
    # the nearest double to the decimal, so a table's text reads back the same placement
    return np.round(np.round(np.asarray(v, np.float64) / resolution) * resolution, 10)


def run_cell(ctx: _Context, budget: int, a_s: float, left_out: str, note=lambda s: None) -> dict:
    """Optimise one cell; returns its JSON record."""
    from slicejax.errors import BudgetError
    from slicejax.io.tables import table_placement
    from slicejax.optimise import make_bounds, minimise_placement
    from slicejax.slices import placement_elevations

    cfg = ctx.cfg
    t0 = time.perf_counter()
    row, _ = table_placement(budget, cfg.table or None, cfg.theta_max, cfg.min_step)
    start = [float(e) for e in placement_elevations(row)]
    rec = {"key": _cell_key(budget, a_s, left_out), "budget": budget, "a_s": a_s, "left_out": left_out,
           "table_a_s": float(row.a_s), "start_elevations": start}
    w = np.asarray([0.0 if m == left_out else 1.0 for m in cfg.materials])
    rot = "phi_0" in cfg.free
    elev, phi_0, rounds, best, steps = np.asarray(start), 0.0, [], None, 0
    # held elevations bound a free theta_max from below
    held = start if "theta_max" in cfg.free and "elevations" not in cfg.free else None
    if held is not None and start[-2] + cfg.min_gap >= cfg.theta_max_range[1]:
        rec.update(feasible=False, reason=f"theta_max_range {list(cfg.theta_max_range)} ends below the last interior "
                   f"elevation {start[-2]:g} + min_gap {cfg.min_gap:g}", seconds=time.perf_counter() - t0)
        return rec
    try:
        for r in range(cfg.rounds + 1):
            pl = _placement(cfg, elev, a_s, phi_0)
            po, batch = _objective(ctx, pl, budget, cfg.k)
            F, mres = _train(po, batch, po.x0(), w)
            rounds.append({"elevations": [float(e) for e in elev], "objective": F, "train_mre": mres})
            if rot:
                rounds[-1]["phi_0"] = phi_0
            if r:
                rounds[-1]["steps"] = steps
            note(f"{rec['key']} round {r}: mean log MRE {F:.4f}")
            if best is None or F < best[0]:
                best = (F, elev.copy(), mres, phi_0)
            if r == cfg.rounds:
                break
            bounds = make_bounds(elev[-1], cfg.min_gap, cfg.theta_max_range, held_elevations=held)
            x, steps = minimise_placement(po, batch, w, bounds, max_steps=cfg.steps, rtol=cfg.rtol, atol=cfg.atol,
                                          solver=cfg.solver)
            x = {k: np.asarray(v, np.float64) for k, v in x.items()}
            if not all(np.all(np.isfinite(v)) for v in x.values()):
                break  # the solver left the objective's domain: keep the best round so far
            top = _rounded(x["theta_max"], cfg.resolution)[None] if "theta_max" in x else elev[-1:]
            inner = _rounded(x["elevations"], cfg.resolution) if "elevations" in x else elev[1:-1]
            new = np.concatenate([elev[:1], inner, top])
            new_phi = float(_rounded(np.mod(x["phi_0"], a_s / 2), cfg.resolution) % (a_s / 2)) if rot else 0.0
            if np.any(np.diff(new) <= 0) or (np.allclose(new, elev) and np.isclose(new_phi, phi_0)):
                break  # converged at this resolution (or rounding merged two elevations)
            elev, phi_0 = new, new_phi
    except BudgetError as e:
        rec.update(feasible=False, reason=str(e), seconds=time.perf_counter() - t0)
        return rec
    F, elev, mres, phi_0 = best
    k = cfg.k
    if cfg.k_search:
        pl = _placement(cfg, elev, a_s, phi_0)
        tried = {cfg.k: F}
        for kk in cfg.k_search:
            if kk not in tried:
                try:
                    po, batch = _objective(ctx, pl, budget, kk)
                except BudgetError:
                    continue
                tried[kk], m = _train(po, batch, po.x0(), w)
                note(f"{rec['key']} k = {kk:g}: mean log MRE {tried[kk]:.4f}")
                if tried[kk] < F:
                    F, k, mres = tried[kk], kk, m
        rec["k_tried"] = {f"{a:g}": v for a, v in tried.items()}
        rec["k"] = k
    rec.update(feasible=True, rounds=rounds, elevations=[float(e) for e in elev],
               train_start=rounds[0]["objective"], train_end=F,
               train_start_mre=rounds[0]["train_mre"], train_end_mre=mres)
    if rot:
        rec["phi_0"] = phi_0
    if left_out:
        rec["test_start_mre"] = _score(ctx, _placement(cfg, start, a_s), budget, left_out, cfg.k)
        rec["test_mre"] = _score(ctx, _placement(cfg, elev, a_s, phi_0), budget, left_out, k)
    rec["seconds"] = time.perf_counter() - t0
    return rec


_contexts: dict = {}
"""This process's context of the last configuration: its materials and references are
loaded once for all the cells it computes."""


def compute_cell(cfg: OptimiseConfig, cell: OptCell, x64: bool | None = None, notes: bool = False) -> dict:
    """The record of one cell (pure in the configuration and the cell; a Dask worker adopts
    the submitting process's ``x64``); ``notes`` prints each round's objective on stderr, since
    a cell takes minutes."""
    from slicejax.study.framework import adopt_x64

    adopt_x64(x64)
    fp = cfg.fingerprint()
    if fp not in _contexts:
        _contexts.clear()  # free the previous configuration's references first
        _contexts[fp] = _Context(cfg)
    note = (lambda m: print(f"optimise: {m}", file=sys.stderr, flush=True)) if notes else (lambda m: None)
    return run_cell(_contexts[fp], cell.budget, cell.a_s, cell.left_out, note=note)


def _store(out: Path, commit: str):
    """The journal of ``out``'s cells; ``run.json`` holds the configuration they belong to."""
    from slicejax.study.framework import JournalStore

    return JournalStore(out / CELLS, lambda rec: "key" in rec, lambda rec: rec["key"], stamp={"commit": commit})


def read_cells(out) -> dict[str, dict]:
    """The cell records of ``out``/cells.jsonl by key (a line cut by a kill is dropped)."""
    from slicejax.io.study_store import read_journal

    return {c["key"]: c for c in read_journal(Path(out) / CELLS, lambda rec: "key" in rec)}


def _refuse(out: Path, holds: str):
    raise OutFolderError(f"{out}: holds {holds}; discard them or use another output folder", "discard",
                         out=str(out), holds=holds)


def run_study(cfg: OptimiseConfig, out, *, restart: bool = False, quiet: bool = False, argv=None,
              scheduler=None) -> dict:
    """Run the cells not yet in ``out``/cells.jsonl (a run with another configuration there
    is refused unless ``restart``), in-process or on the Dask cluster at ``scheduler``, then
    write the report. Returns {"computed", "cells"}."""
    from slicejax.study.framework import Study, executor, git_commit, remote_x64, run

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run_file, cells_file = out / RUN, out / CELLS
    fp = cfg.fingerprint()
    if restart:
        cells_file.unlink(missing_ok=True)
    if cells_file.is_file():
        if not run_file.is_file():
            _refuse(out, f"{CELLS} without {RUN} (the configuration its cells belong to)")
        old = json.loads(run_file.read_text(encoding="utf-8"))
        if old.get("fingerprint") != fp:
            _refuse(out, f"cells of another configuration ({old.get('name')})")
    commit = git_commit()
    with atomic_write(run_file, "w", encoding="utf-8") as f:
        f.write(json.dumps({"name": cfg.name, "fingerprint": fp, "config": cfg.to_dict(),
                            "command": ["python", "-m", "slicejax.study", *(argv or [])],
                            "commit": commit}, indent=1) + "\n")
    store = _store(out, commit)
    runner = executor(scheduler)
    x64 = remote_x64(runner)
    study = Study(name=f"optimise {cfg.name}", tasks=cells(cfg),
                  compute=functools.partial(compute_cell, cfg, x64=x64, notes=not quiet), label=lambda c, rec: c.key)
    summary = run(study, store, runner, quiet=quiet)
    write_report(cfg, out)
    return {"computed": summary.tasks_run, "cells": len(read_cells(out))}


# --------------------------------------------------------------------------- report


def _summary(cfg: OptimiseConfig, cells: dict) -> list[dict]:
    """Per budget: the table's start and the best optimised a_s, LOO means over the left-out
    materials (None where a cell is missing or infeasible)."""
    rows = []
    for b in cfg.budgets:
        mine = [c for c in cells.values() if c["budget"] == b]
        if not mine:
            continue
        own = mine[0]["table_a_s"]
        by_a: dict[float, dict] = {}
        for a in sorted({c["a_s"] for c in mine}):
            loo = [c for c in mine if c["a_s"] == a and c["left_out"] and c.get("feasible")]
            allc = [c for c in mine if c["a_s"] == a and not c["left_out"] and c.get("feasible")]
            full = len(loo) == len(cfg.materials)
            by_a[a] = {"start": float(np.mean([c["test_start_mre"] for c in loo])) if full else None,
                       "opt": float(np.mean([c["test_mre"] for c in loo])) if full else None,
                       "elevations": allc[0]["elevations"] if allc else None,
                       "phi_0": allc[0].get("phi_0", 0.0) if allc else 0.0}
        start = by_a.get(own, {}).get("start")
        cand = [(v["opt"], a) for a, v in by_a.items() if v["opt"] is not None and v["elevations"]]
        best = min(cand) if cand else None
        rows.append({"budget": b, "table_a_s": own, "start_elevations": mine[0]["start_elevations"],
                     "table_mre": start, "by_a_s": by_a,
                     "opt_a_s": best[1] if best else None, "opt_mre": best[0] if best else None,
                     "elevations": by_a[best[1]]["elevations"] if best else None,
                     "phi_0": by_a[best[1]]["phi_0"] if best else 0.0})
    return rows


def _fmt(v, spec=".2f") -> str:
    return "–" if v is None else format(v, spec)


def _elev_text(e) -> str:
    return " ".join(f"{x:g}" for x in e)


def write_report(cfg: OptimiseConfig, out) -> list[dict]:
    """table1.csv, results.md, summary.json and the figures from the cells in ``out``."""
    out = Path(out)
    rows = _summary(cfg, read_cells(out))
    with atomic_write(out / "table1.csv", "w", encoding="utf-8", newline="") as f:
        rot = any(r["phi_0"] for r in rows)  # the phi_0 column only where a rotation was found
        f.write("n_max,e_s,a_s,elevations" + (",phi_0" if rot else "") + "\n")
        for r in rows:
            if r["elevations"] is not None:
                f.write(f"{r['budget']},,{r['opt_a_s']:g},{_elev_text(r['elevations'])}"
                        + (f",{r['phi_0']:g}" if rot else "") + "\n")
    grid = "the full grid" if (cfg.theta_step, cfg.phi_step) == (2.0, 2.0) else \
        f"a {cfg.theta_step:g}° x {cfg.phi_step:g}° grid"
    lines = [f"# Placement optimiser: {cfg.name}", "", cfg.description, "",
             f"Leave-one-out over {len(cfg.materials)} materials: each material's MRE on {grid} at the "
             f"placement optimised on the others (objective: mean log MRE on {cfg.n_points} seeded grid points, "
             f"{cfg.solver}, {cfg.rounds} rounds x {cfg.steps} steps), against the Table 1 placement it starts "
             f"from. Method: {cfg.interp}, transform {cfg.transform}.", "",
             "| n | Table 1 (e_s / a_s) | Table 1 LOO MRE % | optimised a_s | optimised LOO MRE % | gain % | "
             "optimised elevations (all materials) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        gain = None if r["table_mre"] is None or r["opt_mre"] is None else 100 * (1 - r["opt_mre"] / r["table_mre"])
        e_s = max(np.diff(r["start_elevations"]))
        lines.append(f"| {r['budget']} | {e_s:g} / {r['table_a_s']:g} | {_fmt(r['table_mre'])} | "
                     f"{_fmt(r['opt_a_s'], 'g')} | {_fmt(r['opt_mre'])} | {_fmt(gain, '.1f')} | "
                     f"{_elev_text(r['elevations']) if r['elevations'] else '–'} |")
    lines += ["", "Per a_s (LOO mean MRE %, start -> optimised):", ""]
    for r in rows:
        parts = [f"a_s {a:g}: {_fmt(v['start'])} -> {_fmt(v['opt'])}" for a, v in r["by_a_s"].items()]
        lines.append(f"- n = {r['budget']}: " + "; ".join(parts))
    with atomic_write(out / "results.md", "w", encoding="utf-8") as f:
        f.write("\n".join(lines) + "\n")
    with atomic_write(out / "summary.json", "w", encoding="utf-8") as f:
        f.write(json.dumps(rows, indent=1, default=str) + "\n")
    if rows:
        _figures(cfg, rows, out)
    return rows


def _figures(cfg: OptimiseConfig, rows, out: Path) -> None:
    from slicejax import plotting
    from slicejax.plotting.style import METHOD_COLOURS, ramp

    n = np.asarray([r["budget"] for r in rows])
    nan = lambda v: math.nan if v is None else v  # noqa: E731
    curves = {"Table 1": np.asarray([nan(r["table_mre"]) for r in rows]),
              "optimised": np.asarray([nan(r["opt_mre"]) for r in rows])}
    fig = plotting.mre_curves_figure([("leave-one-out", n, curves)], title=f"mean MRE over {len(cfg.materials)} "
                                     "materials", width=6.4, emphasis="optimised",
                                     colours={"Table 1": METHOD_COLOURS["ref2"], "optimised": METHOD_COLOURS["slices"]})
    with atomic_path(out / "mre_vs_n.png") as tmp:
        fig.savefig(tmp, format="png")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 3.6), layout="constrained")
    ax = fig.add_subplot()
    for i, r in enumerate(rows):
        if r["elevations"] is None:
            continue
        c = ramp(i, len(rows))
        ax.plot(r["elevations"], [i] * len(r["elevations"]), "o-", color=c, lw=1.6,
                label=f"n = {r['budget']} (a_s {r['opt_a_s']:g}°)")
        ax.plot(r["start_elevations"], [i] * len(r["start_elevations"]), "|", color="0.35", ms=16, mew=1.5)
    ax.set_xlabel("elevation (degrees)")
    ax.set_yticks(range(len(rows)), [str(r["budget"]) for r in rows])
    ax.set_ylabel("budget n")
    ax.set_ylim(-0.6, len(rows) - 0.4)
    ax.set_xlim(0, cfg.theta_max)
    ax.set_title("optimised elevations (dots) and Table 1's (grey ticks)")
    with atomic_path(out / "elevations.png") as tmp:
        fig.savefig(tmp, format="png")


# --------------------------------------------------------------------------- command line


def register(sub) -> None:
    p = sub.add_parser("optimise", help="differentiable placement optimiser: Table 1 vs optimised "
                       "elevations, leave-one-out (issue 17)")
    p.add_argument("--config", help="study TOML (default configs/optimise.toml)")
    p.add_argument("--quick", action="store_true", help="the quick variant (configs/optimise-quick.toml)")
    p.add_argument("--out", help=f"output folder (default {DEFAULT_OUT}/, with --quick {QUICK_OUT}/); "
                   "its finished cells are resumed")
    p.add_argument("--restart", action="store_true", help="discard the finished cells in --out")
    p.add_argument("--report-only", action="store_true", help="write the report from the cells in --out, "
                   "computing none")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the cells on a dask.distributed cluster (e.g. tcp://host:8786)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--update-checked-in", action="store_true",
                   help="allow rewriting results that git tracks in the output folder (checked-in studies)")
    p.set_defaults(func=cmd_optimise)


def output_folder(args) -> Path:
    if getattr(args, "out", None) is not None:
        return Path(args.out)
    return Path(QUICK_OUT if getattr(args, "quick", False) else DEFAULT_OUT)


def cmd_optimise(args) -> int:
    cfg = load_config(args.config or (QUICK_CONFIG if args.quick else DEFAULT_CONFIG))
    out = output_folder(args)
    if args.report_only:
        rows = write_report(cfg, out)
        res = {"computed": 0, "cells": len(read_cells(out))}
    else:
        try:
            res = run_study(cfg, out, restart=args.restart, quiet=args.quiet, argv=getattr(args, "argv", None),
                            scheduler=getattr(args, "scheduler", None))
        except OutFolderError as e:
            raise OptimiseConfigError(f"{e.facts['out']}: holds {e.facts['holds']}; pass --restart to discard them, "
                                      "or give another --out") from None
        rows = _summary(cfg, read_cells(out))
    if args.json:
        print(json.dumps({**res, "out": str(out), "summary": rows}, default=str))
    else:
        print(f"{res['cells']} cells ({res['computed']} computed) -> {out}/results.md, table1.csv", file=sys.stderr)
    return 0
