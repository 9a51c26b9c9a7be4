"""``python -m slicejax.study compare``: adaptive slices against uniform sampling (paper Sec. 7.1,
Table 2, Figs. 8-10).

For every material of the configuration (default ``configs/compare.toml``: the Kurt library
and every measured file in ``../shared/data/rgl_isotropic_rgb``) and every budget (a uniform
scheme's sample count) it scores, on the evaluation grid:

* ``slices``: adaptive slices (Algorithms 1-2, reconstruction Sec. 5) with the placement of
  the study's table (``slicejax.io.tables.placement_for``; the paper's Table 1 when the
  placement study has not been run);
* ``ref2``: the Ref. [2] variant, the same placement without horizontal/vertical slices;
* ``barycentric`` and ``rbf``: the scheme's reciprocal pairs with the baselines of
  :mod:`slicejax.baselines`.

Outputs in ``--out`` (default ``studies/compare/``): ``results.csv`` (every cell),
``table2.md``/``table2.csv`` (the paper's Table 2 layout at the table budgets), ``fig8.png``
(MRE vs n per material), ``fig9.png`` (bars at the table budgets), ``fig10_<material>.png``
(sphere renderings under point lights: reference, barycentric, RBF, slices, differences x10,
CIE Delta E 2000 / PSNR), and ``summary.json`` with the headline figures: the mean MRE ratio
barycentric/slices and RBF/slices (overall, simulated and measured materials separately)
and how many samples each method needs to reach the error slices reach at
``reference_n`` (8911). Cells are appended to ``cells.jsonl`` as they finish, so a rerun
with the same configuration resumes.
"""

from __future__ import annotations

import csv
import glob
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

import slicejax
from slicejax.defaults import DEFAULT_INTERP, DEFAULT_TRANSFORM, DEFAULT_TRANSFORM_REL
from slicejax.errors import ConfigError
from slicejax.io import schema
from slicejax.io.files import atomic_path, atomic_write
from slicejax.study.framework import JournalStore, Study, file_digest, fingerprint, git_commit, run

__all__ = ["CompareConfig", "CompareConfigError", "load_config", "run_compare", "summarize", "cmd_compare",
           "DEFAULT_CONFIG", "DEFAULT_OUT", "METHODS"]

ROOT = Path(slicejax.__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "configs" / "compare.toml"
DEFAULT_OUT = ROOT / "studies" / "compare"
METHODS = ("slices", "ref2", "barycentric", "rbf")
CELLS = "cells.jsonl"  # the cells' journal in the output folder
LABELS = {"slices": "Ours (slices)", "ref2": "Ref. [2]", "barycentric": "Baryc.", "rbf": "RBF"}
METRICS = ["mre_percent", "log_rmse"]  # what every cell holds (part of its fingerprint)
PAPER = {"mean_mre_ratio": {"barycentric/slices": 7.5, "rbf/slices": 3.9}, "fewer_samples": "2-5x"}


class CompareConfigError(ConfigError):
    """The configuration is invalid; the message is one line naming the key (a user error:
    the study CLI prints it and exits 2)."""


@dataclass(frozen=True)
class CompareConfig:
    """A resolved comparison study (host side).

    Attributes:
        name: study name.
        materials: library material names.
        bsdf: measured .bsdf files (absolute paths).
        table_schemes: schemes of Table 2 / Fig. 9 (paper: 14 and 19).
        curve_schemes: schemes of the MRE-vs-n curves (Fig. 8); the table schemes are added.
        reference_n: the budget whose slices MRE the other methods must reach (paper: 8911).
        methods: subset of METHODS.
        placement_table: slices placement table (None: the default table).
        interp: interpolation along slices ("linear" or "pchip"), without [tuning].
        transform: slices' value transform ("none" | "log"), without [tuning].
        transform_rel: its offset (fraction of the intersections' channel maximum).
        algorithm: Algorithm 1's k, p1, p2.
        rbf: RBF kernel, shape, transform, log_delta, without [tuning].
        tuning: the ``[tuning]`` section (:mod:`slicejax.study.tuning`) or None: each
            material's settings are then chosen on the other fold of its kind.
        theta_step, phi_step: evaluation grid steps, degrees.
        render_materials: materials rendered for Fig. 10 (names or bsdf stems).
        render_scheme: the budget of Fig. 10 (paper: 8911 samples, scheme 14).
        render_size: image side, pixels.
    """

    name: str = "compare"
    materials: tuple[str, ...] = ()
    bsdf: tuple[str, ...] = ()
    table_schemes: tuple[int, ...] = (14, 19)
    curve_schemes: tuple[int, ...] = (1, 5, 8, 11, 14, 16, 19, 22)
    reference_n: int = 8911
    methods: tuple[str, ...] = METHODS
    placement_table: str | None = None
    interp: str = DEFAULT_INTERP
    transform: str = DEFAULT_TRANSFORM
    transform_rel: float = DEFAULT_TRANSFORM_REL
    algorithm: dict = field(default_factory=lambda: {"k": 0.9, "p1": 5, "p2": 5})
    rbf: dict = field(default_factory=dict)
    tuning: dict | None = None
    theta_step: float = 2.0
    phi_step: float = 2.0
    render_materials: tuple[str, ...] = ()
    render_scheme: int = 14
    render_size: int = 128

    @property
    def schemes(self) -> tuple[int, ...]:
        return tuple(sorted(set(self.curve_schemes) | set(self.table_schemes)))

    def fixed_setting(self, method: str) -> dict:
        """A method's setting without [tuning] (the configuration's)."""
        if method in ("slices", "ref2"):
            return {"interp": self.interp, "transform": self.transform,
                    "rel": self.transform_rel if self.transform != "none" else None}
        if method == "rbf":
            return dict(self.rbf)
        return {}

    def fingerprint(self, method: str, setting: dict | None = None) -> str:
        """Hash of what one method's cells depend on: the evaluation grid, the metrics, the
        method's setting, and for slices / Ref. [2] Algorithm 1's parameters and the
        placement table's content (with its paper fallback). Adding budgets, or changing
        another method's settings, recomputes nothing; with [tuning], adding a material
        changes the folds, and with them the settings of the materials whose fold's choice
        changes."""
        from slicejax.io.tables import PAPER_TABLE, default_table_path

        setting = self.fixed_setting(method) if setting is None else setting
        d: dict = {"method": method, "grid": [self.theta_step, self.phi_step], "metrics": METRICS,
                   "setting": setting}
        if method in ("slices", "ref2"):
            tables = [Path(self.placement_table) if self.placement_table else default_table_path(), PAPER_TABLE]
            d.update(algorithm=self.algorithm, tables=[file_digest(t) for t in tables])
        return fingerprint(d)


_ALLOWED = {
    "": {"name", "description", "materials", "budgets", "methods", "slices", "rbf", "evaluation", "render",
         "tuning"},
    "materials": {"names", "kurt_library", "bsdf", "bsdf_dirs"},
    "budgets": {"table", "curve", "reference_n"},
    "methods": {"names"},
    "slices": {"table", "interp", "transform", "transform_rel", "k", "p1", "p2"},
    "rbf": {"kernel", "shape", "transform", "log_delta"},
    "tuning": {"folds", "schemes", "theta_step", "phi_step", "transform", "interp", "rbf_kernel", "rbf_shape",
               "rbf_transform"},
    "evaluation": {"theta_step", "phi_step"},
    "render": {"materials", "scheme", "size"},
}


def load_config(path: str | os.PathLike) -> CompareConfig:
    """Read and check a comparison TOML (relative paths are relative to the repository root).

    Raises:
        CompareConfigError: unreadable file, unknown key or bad value (one line).
    """
    from slicejax.baselines import RBF_KERNELS, RBF_TRANSFORMS
    from slicejax.baselines.schemes import N_SCHEMES, scheme_sizes
    from slicejax.io.materials import library

    p = Path(path)
    raw = schema.read_toml(p, "a comparison study TOML file", error=CompareConfigError)

    def bad(msg):
        raise CompareConfigError(f"{path}: {msg}")

    def number(key, v, **kw):
        return schema.number(str(path), key, v, error=CompareConfigError, **kw)

    for sec, keys in _ALLOWED.items():
        d = raw if sec == "" else raw.get(sec, {})
        if not isinstance(d, dict):
            bad(f"[{sec}] must be a table")
        schema.unknown_keys(f"{path}: [{sec or 'top level'}]", d, sorted(keys), error=CompareConfigError)
    m = raw.get("materials", {})
    lib = library()
    names = list(m.get("names", []))
    if m.get("kurt_library", False):
        names += [n for n in lib if n.startswith("kurt-") and n not in names]
    for n in names:
        if n not in lib:
            bad(f"[materials] names: {n!r} is not in the library")

    def resolve_path(s):
        q = Path(s)
        return q if q.is_absolute() else (ROOT / q)

    files = [str(resolve_path(f)) for f in m.get("bsdf", [])]
    for d in m.get("bsdf_dirs", []):
        files += sorted(glob.glob(str(resolve_path(d) / "*.bsdf")))
    for f in files:
        if not Path(f).is_file():
            bad(f"[materials] bsdf: {f}: no such file")
    if not names and not files:
        bad("[materials]: no material and no .bsdf file")
    b = raw.get("budgets", {})
    table = tuple(number("[budgets] table: scheme", k, integer=True)
                  for k in b.get("table", (14, 19)))
    curve = tuple(number("[budgets] curve: scheme", k, integer=True)
                  for k in b.get("curve", (1, 5, 8, 11, 14, 16, 19, 22)))
    for k in table + curve:
        if not 1 <= k <= N_SCHEMES:
            bad(f"[budgets]: scheme {k} does not exist (1..{N_SCHEMES})")
    counts = {h * (h + 1) // 2 for h in scheme_sizes()}
    ref_n = number("[budgets] reference_n", b.get("reference_n", 8911), integer=True)
    if ref_n not in counts or ref_n not in {scheme_sizes()[k - 1] * (scheme_sizes()[k - 1] + 1) // 2
                                            for k in set(curve) | set(table)}:
        bad(f"[budgets] reference_n = {ref_n} must be the sample count of one of the budgets' schemes")
    methods = tuple(raw.get("methods", {}).get("names", METHODS))
    for meth in methods:
        if meth not in METHODS:
            bad(f"[methods] names: {meth!r}; allowed: {list(METHODS)}")
    if "slices" not in methods:
        bad("[methods] names must include 'slices' (the ratios are relative to it)")
    s = raw.get("slices", {})
    interp = s.get("interp", DEFAULT_INTERP)
    if interp not in ("linear", "pchip"):
        bad(f"[slices] interp = {interp!r}; allowed: linear, pchip")
    transform = s.get("transform", DEFAULT_TRANSFORM)
    if transform not in ("none", "log"):
        bad(f"[slices] transform = {transform!r}; allowed: none, log")
    t_rel = number("[slices] transform_rel", s.get("transform_rel", DEFAULT_TRANSFORM_REL), lo=0, lo_open=True,
                   hi=1e3)
    tuning = _load_tuning(raw.get("tuning"), set(curve) | set(table), bad, number)
    r = dict(raw.get("rbf", {}))
    if r.get("kernel", RBF_KERNELS[0]) not in RBF_KERNELS:
        bad(f"[rbf] kernel = {r['kernel']!r}; allowed: {list(RBF_KERNELS)}")
    if r.get("transform", RBF_TRANSFORMS[0]) not in RBF_TRANSFORMS:
        bad(f"[rbf] transform = {r['transform']!r}; allowed: {list(RBF_TRANSFORMS)}")
    if "shape" in r:
        number("[rbf] shape", r["shape"], lo=0, lo_open=True)
    ev = raw.get("evaluation", {})
    from slicejax.grid import Grid

    steps = [number(f"[evaluation] {k}", ev.get(k, 2.0), lo=0, lo_open=True) for k in ("theta_step", "phi_step")]
    try:
        Grid(*steps, 80.0)
    except ValueError as e:
        bad(f"[evaluation] {e}")
    rd = raw.get("render", {})
    stems = set(names) | {Path(f).stem for f in files}
    rmats = tuple(rd.get("materials", (names + [Path(f).stem for f in files])[:3]))
    for n in rmats:
        if n not in stems:
            bad(f"[render] materials: {n!r} is not one of the study's materials")
    rs = number("[render] scheme", rd.get("scheme", table[0]), integer=True)
    if rs not in set(curve) | set(table):
        bad(f"[render] scheme = {rs} must be one of the budgets' schemes")
    algorithm = {"k": number("[slices] k", s.get("k", 0.9), lo=0, hi=1),
                 "p1": number("[slices] p1", s.get("p1", 5), lo=0, integer=True),
                 "p2": number("[slices] p2", s.get("p2", 5), lo=0, integer=True)}
    from slicejax import pipeline

    try:
        pipeline.check_algorithm(algorithm["k"], algorithm["p1"], algorithm["p2"])
    except pipeline.AlgorithmError as e:
        bad(f"[slices] {e}")
    return CompareConfig(
        name=str(raw.get("name", p.stem)), materials=tuple(names), bsdf=tuple(files), table_schemes=table,
        curve_schemes=curve, reference_n=ref_n, methods=methods,
        placement_table=str(resolve_path(s["table"])) if s.get("table") else None, interp=interp,
        transform=transform, transform_rel=t_rel, tuning=tuning,
        algorithm=algorithm,
        rbf=r, theta_step=steps[0], phi_step=steps[1], render_materials=rmats, render_scheme=rs,
        render_size=number("[render] size", rd.get("size", 128), lo=1, integer=True))


def _load_tuning(t, schemes, bad, num) -> dict | None:
    """The checked ``[tuning]`` section, or None when there is none."""
    if t is None:
        return None
    from slicejax.baselines import RBF_KERNELS
    from slicejax.grid import Grid
    from slicejax.study.tuning import parse_transform
    from slicejax.transform import TransformSpec

    def items(key, default, kind, what):
        v = t.get(key, default)
        if not isinstance(v, list) or not v or not all(isinstance(x, kind) and not isinstance(x, bool) for x in v):
            bad(f"[tuning] {key} = {str(v)[:60]}: expected a non-empty list of {what}")
        return list(v)

    def number(key, default, **kw):
        return num(f"[tuning] {key}", t.get(key, default), **kw)

    out = {"folds": number("folds", 2, lo=2, integer=True), "schemes": items("schemes", None, int, "scheme numbers"),
           "theta_step": number("theta_step", 4.0), "phi_step": number("phi_step", 6.0),
           "transform": items("transform", ["none"], str, "'none' / 'log:REL' strings"),
           "interp": items("interp", [DEFAULT_INTERP], str, "interpolations"),
           "rbf_kernel": items("rbf_kernel", ["matern32"], str, "kernel names"),
           "rbf_shape": items("rbf_shape", [0.3], (int, float), "numbers"),
           "rbf_transform": items("rbf_transform", ["log:1e-3"], str, "'none' / 'log:REL' strings")}
    if not set(out["schemes"]) <= schemes:
        bad(f"[tuning] schemes = {out['schemes']} must be a subset of the budgets' schemes")
    try:
        Grid(out["theta_step"], out["phi_step"], 80.0)
        for x in out["transform"] + out["rbf_transform"]:
            kind, rel = parse_transform(x)
            if rel is not None:
                TransformSpec(kind, rel)
    except ValueError as e:
        bad(f"[tuning] {e}")
    for i in out["interp"]:
        if i not in ("linear", "pchip"):
            bad(f"[tuning] interp {i!r}; allowed: linear, pchip")
    for k in out["rbf_kernel"]:
        if k not in RBF_KERNELS:
            bad(f"[tuning] rbf_kernel {k!r}; allowed: {list(RBF_KERNELS)}")
    for x in out["rbf_shape"]:
        if not (math.isfinite(x) and x > 0):
            bad(f"[tuning] rbf_shape {x!r} must be > 0")
    return out


# --------------------------------------------------------------------------- cells


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _sources(cfg: CompareConfig):
    from slicejax.io.sources import resolve

    for n in cfg.materials:
        yield "simulated", resolve(material=n)
    for f in cfg.bsdf:
        yield "measured", resolve(bsdf=f)


def material_settings(cfg: CompareConfig, choice: dict | None, kinds: dict[str, str]) -> dict:
    """{material: {method: setting}}: the fixed settings, or with [tuning] those chosen on
    the other fold of the material's kind."""
    from slicejax.study.tuning import folds_of

    out = {}
    for kind in set(kinds.values()):
        names = sorted(m for m, k in kinds.items() if k == kind)
        fold = folds_of(names, cfg.tuning["folds"]) if cfg.tuning else {}
        for m in names:
            row = {}
            for meth in cfg.methods:
                ch = choice[kind][fold[m]].get(meth) if choice else None
                if choice and ch is None and meth in ("slices", "ref2", "rbf"):
                    _log(f"  note: {m}: no {meth} setting could be tuned on the other fold; the "
                         f"configuration's is used")
                row[meth] = ch["setting"] if ch else cfg.fixed_setting(meth)
            out[m] = row
    return out


def _cell(cfg: CompareConfig, src, kind: str, method: str, k: int, setting: dict, ref, grid) -> dict:
    """One (material, method, scheme) cell: MRE and log-RMSE on the grid."""
    from slicejax.baselines.schemes import scheme
    from slicejax.method import Slices
    from slicejax.sampling import BudgetError
    from slicejax.study.tuning import build

    n = scheme(k).n
    t0 = time.perf_counter()
    extra = {}
    try:
        rec = build(cfg, method, src, k, setting)
    except BudgetError:
        mre, lr, left = math.nan, math.nan, 0
        extra = {"note": "n < n0 of the placement"}
    else:
        score = rec.score(ref, grid)
        mre, lr, left = score.mre, score.log_rmse, score.left_out
        if isinstance(rec, Slices):
            extra = {"e_s": rec.placement.e_s, "a_s": rec.placement.a_s, "n0": rec.n0, "exhausted": rec.exhausted}
    return {"material": src.name, "kind": kind, "method": method, "scheme": k, "n": n, "mre_percent": float(mre),
            "log_rmse": float(lr), "left_out": int(left), "seconds": time.perf_counter() - t0, "setting": setting,
            **extra}


def journaled(cfg: CompareConfig, out: Path) -> tuple[list[dict], dict | None]:
    """(cells, choice) as :func:`run_compare` would return them from what ``out`` already
    holds, computing nothing: the reports of an interrupted or finished run."""
    sources = list(_sources(cfg))
    kinds = {src.name: kind for kind, src in sources}
    choice = None
    if cfg.tuning:
        from slicejax.study.tuning import choose, journaled_cells

        choice = choose(cfg, journaled_cells(cfg, out), kinds)
    _, _, cells = _journaled_cells(cfg, out, choice, kinds)
    return [c for c in cells if c["scheme"] in cfg.schemes and c["method"] in cfg.methods], choice


class CompareTask(NamedTuple):
    """One unit of work: a (material, method, scheme) cell, or (method "render") Fig. 10 of a
    render material, which is drawn on every run that visits it."""

    source: int  # index into the study's sources
    material: str
    kind: str
    method: str
    scheme: int

    @property
    def key(self) -> tuple:
        return (self.material, self.method, self.scheme)


def cell_key(c: dict) -> tuple:
    """The task key of a journaled cell."""
    return (c["material"], c["method"], c["scheme"])


def _journaled_cells(cfg: CompareConfig, out: Path, choice, kinds):
    """(settings per material, their fingerprints, the cells of ``out/cells.jsonl`` computed
    with them)."""
    from slicejax.io.study_store import read_journal

    settings = material_settings(cfg, choice, kinds)
    fps = {m: {meth: cfg.fingerprint(meth, st) for meth, st in row.items()} for m, row in settings.items()}
    cells = read_journal(out / CELLS, _keep(fps))
    return settings, fps, cells


def _keep(fps):
    return lambda c: c.get("config") == fps.get(c.get("material"), {}).get(c.get("method"))


class _CellStore(JournalStore):
    """``cells.jsonl`` (a cell is done when the journal holds it with its method's fingerprint
    for that material); a render task is never done, and its figure is written at once."""

    def __init__(self, out: Path, fps: dict, commit: str):
        super().__init__(out / CELLS, _keep(fps), cell_key,
                         stamp=lambda c: {"config": fps[c["material"]][c["method"]], "commit": commit})
        self.out = out

    def done(self, task) -> bool:
        return task.method != "render" and super().done(task)

    def put(self, task, result) -> None:
        if task.method == "render":  # written at once: a stopped run keeps the renders it made
            _save_render(self.out, task.material, result)
        else:
            super().put(task, result)


class _Cells:
    """The compute function of the comparison's tasks: the material's reference on the
    evaluation grid is kept while its cells come, one material at a time."""

    def __init__(self, cfg: CompareConfig, sources, settings: dict, grid, progress: bool):
        self.cfg, self.sources, self.settings, self.grid, self.progress = cfg, sources, settings, grid, progress
        self._ref: tuple | None = None

    def __call__(self, t: CompareTask):
        from slicejax.io.reference import reference_grid

        src = self.sources[t.source][1]
        if t.method == "render":
            return _render(self.cfg, src, self.settings[src.name])
        if self._ref is None or self._ref[0] != t.source:
            self._ref = None  # free the previous material's reference first
            self._ref = (t.source, reference_grid(src, self.grid, progress=self.progress))
        return _cell(self.cfg, src, t.kind, t.method, t.scheme, self.settings[src.name][t.method], self._ref[1],
                     self.grid)


def plan(cfg: CompareConfig, sources) -> list[CompareTask]:
    """Every material's table budgets first, then the curves (an interrupted run has its
    headline cells); a material's cells together, its Fig. 10 after its table cells."""
    phases = [list(cfg.table_schemes), [k for k in cfg.schemes if k not in cfg.table_schemes]]
    tasks = []
    for phase, schemes in enumerate(phases):
        for i, (kind, src) in enumerate(sources):
            tasks += [CompareTask(i, src.name, kind, m, k) for k in schemes for m in cfg.methods]
            if phase == 0 and src.name in cfg.render_materials:
                tasks.append(CompareTask(i, src.name, kind, "render", 0))
    return tasks


def _cell_line(t: CompareTask, cell) -> str | None:
    if t.method == "render":
        return None
    return (f"  {t.material}: {t.method} n={cell['n']}: MRE {cell['mre_percent']:.3f} %, log-RMSE "
            f"{cell['log_rmse']:.4f} ({cell['seconds']:.1f} s)")


def run_compare(cfg: CompareConfig, out: Path, progress: bool = True) -> tuple[list[dict], dict | None]:
    """Compute every (material, method, scheme) cell not already in ``out/cells.jsonl``,
    after the tuning cells (``tuning.jsonl``) when the configuration has [tuning]. Returns
    (cells, choice) with choice the tuning's per-fold settings (None without tuning)."""
    from slicejax.grid import Grid

    out.mkdir(parents=True, exist_ok=True)
    grid = Grid(cfg.theta_step, cfg.phi_step, 80.0)
    sources = list(_sources(cfg))
    kinds = {src.name: kind for kind, src in sources}
    choice = None
    if cfg.tuning:
        from slicejax.study.tuning import choose, run_tuning

        if progress:
            _log(f"tuning: {len(sources)} materials, schemes {cfg.tuning['schemes']}, grid "
                 f"{cfg.tuning['theta_step']:g}/{cfg.tuning['phi_step']:g} deg")
        choice = choose(cfg, run_tuning(cfg, out, sources, progress), kinds)
    settings = material_settings(cfg, choice, kinds)
    fps = {m: {meth: cfg.fingerprint(meth, st) for meth, st in row.items()} for m, row in settings.items()}
    store = _CellStore(out, fps, git_commit())  # the code computing this run's cells (each cell says which)
    tasks = plan(cfg, sources)
    study = Study(name="compare", tasks=tasks,
                  compute=_Cells(cfg, sources, settings, grid, progress),
                  cells=lambda t: 0 if t.method == "render" else 1,
                  label=lambda t, c: f"{t.material} {t.method} n={_n_of(t.scheme)}" if t.method != "render" else None,
                  line=_cell_line)
    run(study, store, quiet=not progress)
    # the journal may hold cells of materials, schemes or methods this config no longer has
    names = set(kinds)
    cells = [c for c in store.records
             if c["material"] in names and c["scheme"] in cfg.schemes and c["method"] in cfg.methods]
    return cells, choice


def _save_render(out: Path, name: str, rendered) -> None:
    fig, scores = rendered
    with atomic_path(out / f"fig10_{name}.png") as tmp:
        fig.savefig(tmp, format="png", dpi=fig.dpi)
    with atomic_write(out / f"fig10_{name}.json", "w") as f:
        f.write(json.dumps(scores, indent=1))


def render_only(cfg: CompareConfig, out: Path) -> None:
    """Fig. 10 for the render materials with the settings the study gives them (tuned on
    the other fold), computing no cell."""
    sources = list(_sources(cfg))
    kinds = {src.name: kind for kind, src in sources}
    choice = None
    if cfg.tuning:
        from slicejax.study.tuning import choose, journaled_cells

        choice = choose(cfg, journaled_cells(cfg, out), kinds)
    settings = material_settings(cfg, choice, kinds)
    for _, src in sources:
        if src.name in cfg.render_materials:
            _log(f"  rendering {src.name}")
            _save_render(out, src.name, _render(cfg, src, settings[src.name]))


def _render(cfg: CompareConfig, src, settings: dict):
    """Fig. 10 for one material: sphere renderings of the reference and each reconstruction
    at the render budget, per-pixel Delta E 2000 maps on one scale per row, mean Delta E / PSNR."""
    from slicejax.baselines.schemes import scheme
    from slicejax.brdf import evaluate
    from slicejax.render import compare, render_batch
    from slicejax.sampling import BudgetError
    from slicejax.study import figures
    from slicejax.study.tuning import build

    n = scheme(cfg.render_scheme).n

    def clipped(fn):
        # Every method (and the reference) is shown on its domain theta <= theta_max; the
        # sphere's rim beyond 80 deg shows the value at 80 deg for all of them alike.
        def ev(d):
            d = np.array(d, np.float64)
            d[:, [0, 2]] = np.minimum(d[:, [0, 2]], 80.0)
            return np.asarray(fn(d), np.float64)
        return ev

    size = cfg.render_size
    ref = render_batch(clipped(lambda d: evaluate(src.brdf, d)), "sphere", size)
    comps, scores = {}, {"material": src.name, "n": n, "scheme": cfg.render_scheme}
    for method in ("barycentric", "rbf", "slices"):
        if method not in cfg.methods:
            continue
        try:
            fn = build(cfg, method, src, cfg.render_scheme, settings[method])
        except BudgetError:
            continue
        img = render_batch(clipped(fn), "sphere", size)
        c = compare(ref, img, scale=10.0)
        comps[method] = c
        scores[method] = {"delta_e_mean": float(c.delta_e_mean), "psnr_db": float(c.psnr_db)}
    return figures.fig10(src.name, n, comps, LABELS), scores


# --------------------------------------------------------------------------- summary


def _curve(cells, material, method):
    pts = sorted((c["n"], c["mre_percent"]) for c in cells
                 if c["material"] == material and c["method"] == method and math.isfinite(c["mre_percent"]))
    return np.array([p[0] for p in pts], float), np.array([p[1] for p in pts], float)


def _n_to_reach(n, e, target) -> float | None:
    """Smallest n where the log-log interpolated curve (n, e) reaches e <= target, or None."""
    if len(n) == 0:
        return None
    if e[0] <= target:
        return float(n[0])  # already at the smallest budget (an upper bound)
    for j in range(1, len(n)):
        if e[j] <= target:
            t = (math.log(target) - math.log(e[j - 1])) / (math.log(e[j]) - math.log(e[j - 1]))
            return float(math.exp(math.log(n[j - 1]) + t * (math.log(n[j]) - math.log(n[j - 1]))))
    return None


def summarize(cfg: CompareConfig, cells: list[dict]) -> dict:
    """Headline figures: mean MRE ratios against slices and samples needed to match slices."""
    mats = sorted({c["material"] for c in cells})
    kind = {c["material"]: c["kind"] for c in cells}
    mre = {(c["material"], c["method"], c["scheme"]): c["mre_percent"] for c in cells}
    out = {"paper": PAPER, "mean_mre_ratio": {}, "samples_to_match": {}}
    for group in ("all", "simulated", "measured"):
        gm = [m for m in mats if group == "all" or kind[m] == group]
        if not gm:
            continue
        g = {}
        for meth in cfg.methods:
            if meth == "slices":
                continue
            pairs = [(mre.get((m, meth, k), math.nan), mre.get((m, "slices", k), math.nan))
                     for m in gm for k in cfg.schemes]
            pairs = [(a, b) for a, b in pairs if math.isfinite(a) and math.isfinite(b) and b > 0]
            if pairs:
                a, b = np.array(pairs).T
                # the paper's figure is the ratio of mean MREs; a few files where one method's
                # error explodes (dark reference values) dominate it, so robust ones come too
                g[f"{meth}/slices"] = {"ratio_of_means": float(a.mean() / b.mean()),
                                       "mean_of_ratios": float((a / b).mean()),
                                       "median_of_ratios": float(np.median(a / b)),
                                       "geometric_mean_of_ratios": float(np.exp(np.log(a / b).mean())),
                                       "cases": len(pairs)}
        out["mean_mre_ratio"][group] = g
    ref_k = [k for k in cfg.schemes if _n_of(k) == cfg.reference_n][0]
    for m in mats:
        target = mre.get((m, "slices", ref_k), math.nan)
        row = {"slices_mre_percent": target}
        for meth in cfg.methods:
            if meth == "slices" or not math.isfinite(target):
                continue
            n_star = _n_to_reach(*_curve(cells, m, meth), target)
            row[meth] = {"n": n_star, "ratio": None if n_star is None else n_star / cfg.reference_n,
                         "reached": n_star is not None}
        out["samples_to_match"][m] = row
    out["per_budget"] = per_budget(cfg, cells)
    for group in ("all", "simulated", "measured"):
        for meth in cfg.methods:
            if meth == "slices":
                continue
            r = [v[meth]["ratio"] for m, v in out["samples_to_match"].items()
                 if (group == "all" or kind[m] == group) and meth in v and v[meth]["reached"]]
            nr = sum(1 for m, v in out["samples_to_match"].items()
                     if (group == "all" or kind[m] == group) and meth in v and not v[meth]["reached"])
            out.setdefault("samples_ratio", {}).setdefault(group, {})[meth] = {
                "median": float(np.median(r)) if r else None, "min": float(min(r)) if r else None,
                "max": float(max(r)) if r else None, "reached": len(r), "not_reached_within_budgets": nr}
    return out


def per_budget(cfg: CompareConfig, cells: list[dict], folds: dict[str, int] | None = None) -> dict:
    """Per kind (simulated / measured), table budget and metric: the geometric mean over
    materials of other / slices and how many materials slices win, for every other method;
    with ``folds`` also per fold of the materials (their settings tuned on the other fold)."""
    val = {(c["material"], c["method"], c["scheme"]): c for c in cells}
    kind = {c["material"]: c["kind"] for c in cells}
    out: dict = {}
    for kd in sorted(set(kind.values())):
        names = sorted(m for m in kind if kind[m] == kd)
        groups = {"all": names}
        if folds:
            for f in sorted(set(folds[m] for m in names)):
                groups[f"fold{f}"] = [m for m in names if folds[m] == f]
        for g, ms in groups.items():
            for k in cfg.table_schemes:
                for metric in METRICS:
                    for meth in cfg.methods:
                        if meth == "slices":
                            continue
                        r = []
                        for m in ms:
                            a, b = val.get((m, meth, k)), val.get((m, "slices", k))
                            if a and b and all(math.isfinite(x.get(metric, math.nan)) and x[metric] > 0
                                               for x in (a, b)):
                                r.append(a[metric] / b[metric])
                        if r:
                            out.setdefault(kd, {}).setdefault(g, {}).setdefault(str(_n_of(k)), {}).setdefault(
                                metric, {})[f"{meth}/slices"] = {
                                "geometric_mean": float(np.exp(np.log(r).mean())),
                                "slices_win": int(sum(x > 1 for x in r)), "materials": len(r)}
    return out


def _n_of(k: int) -> int:
    from slicejax.baselines.schemes import scheme_sizes

    h = scheme_sizes()[k - 1]
    return h * (h + 1) // 2


def write_outputs(cfg: CompareConfig, cells: list[dict], out: Path, command: str, choice: dict | None = None) -> dict:
    """results.csv, table2.md/.csv, fig8.png, fig9.png, summary.json, and with tuning
    tuning.json and fair.md."""
    cols = ["material", "kind", "method", "scheme", "n", "mre_percent", "log_rmse", "left_out", "seconds", "e_s",
            "a_s", "n0", "setting", "commit"]
    commits = sorted({c.get("commit", "unknown") for c in cells})
    with atomic_write(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, cols, extrasaction="ignore")
        w.writeheader()
        for c in sorted(cells, key=lambda c: (c["material"], c["method"], c["n"])):
            w.writerow({**c, "setting": json.dumps(c.get("setting", {}), sort_keys=True)})
    mats = sorted({c["material"] for c in cells}, key=lambda m: ({c["material"]: c["kind"] for c in cells}[m], m))
    mre = {(c["material"], c["method"], c["scheme"]): c["mre_percent"] for c in cells}
    lrm = {(c["material"], c["method"], c["scheme"]): c.get("log_rmse", math.nan) for c in cells}
    order = [m for m in ("barycentric", "rbf", "ref2", "slices") if m in cfg.methods]
    md = ["| samples | material | " + " | ".join(LABELS[m] for m in order) + " |",
          "|---|---|" + "---|" * len(order)]
    with atomic_write(out / "table2.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["n", "material"] + order)
        for k in cfg.table_schemes:
            for m in mats:
                v = [mre.get((m, meth, k), math.nan) for meth in order]
                w.writerow([_n_of(k), m] + [f"{x:.4g}" for x in v])
                lr = [lrm.get((m, meth, k), math.nan) for meth in order]
                md.append(f"| {_n_of(k):,} | {m} | " + " | ".join(f"{x:.2f}% / {y:.4f}" for x, y in zip(v, lr))
                          + " |")
    with atomic_write(out / "table2.md", "w") as f:
        f.write(
            f"# Table 2: MRE / log-RMSE of the compared methods (study `{cfg.name}`)\n\n" + "\n".join(md) + "\n\n"
            f"Grid: theta step {cfg.theta_step:g} deg, phi step {cfg.phi_step:g} deg, theta <= 80 deg.\n"
            "Each cell: the paper's MRE, then the log-RMSE (slicejax.metrics).\n"
            + ("Settings of slices, Ref. [2] and RBF: chosen per material on the other fold of its kind "
               "(tuning.json).\n" if choice else f"Slices and Ref. [2]: interpolation along slices `{cfg.interp}`, "
               f"transform `{cfg.transform}`.\n") +
            f"Command: `{command}` at commit `{', '.join(commits)}` (each cell's commit: `results.csv`).\n")

    # Figs. 8 and 9, drawn by slicejax.plotting
    from slicejax.study import figures

    curve_n = sorted({_n_of(k) for k in cfg.schemes})
    with atomic_path(out / "fig8.png") as tmp:
        figures.fig8(cells, mats, order, LABELS, curve_n).savefig(tmp, format="png")
    with atomic_path(out / "fig9.png") as tmp:
        figures.fig9(cells, mats, order, LABELS, [_n_of(k) for k in cfg.table_schemes]).savefig(tmp, format="png")

    summary = {"study": cfg.name, "command": command, "commit": ", ".join(commits),
               "slicejax_version": slicejax.__version__, "config": asdict(cfg), **summarize(cfg, cells)}
    if choice:
        from slicejax.study.tuning import folds_of

        kinds = {c["material"]: c["kind"] for c in cells}
        folds = {}
        for kd in set(kinds.values()):
            folds.update(folds_of(sorted(m for m in kinds if kinds[m] == kd), cfg.tuning["folds"]))
        summary["per_budget"] = per_budget(cfg, cells, folds)
        summary["tuning"] = {kd: {str(f): {"test": v["test"], **{m: {"setting": c["setting"], "score": c["score"]}
                                                               for m, c in v.items() if m != "test"}}
                                  for f, v in fs.items()} for kd, fs in choice.items()}
        with atomic_write(out / "tuning.json", "w") as f:
            f.write(json.dumps({"command": command, "commit": ", ".join(commits), "tuning": cfg.tuning,
                                "choice": choice}, indent=1))
        with atomic_write(out / "fair.md", "w") as f:
            f.write(_fair_md(cfg, summary, command, commits))
    with atomic_write(out / "summary.json", "w") as f:
        f.write(json.dumps(summary, indent=1))
    return summary


def _fair_md(cfg: CompareConfig, summary: dict, command: str, commits) -> str:
    """The fair comparison's headline table: per kind, fold and table budget, the geometric
    mean over materials of RBF / slices (MRE and log-RMSE) and how many slices win."""
    lines = ["# Fair comparison: settings tuned on one fold, scored on the other", "",
             "Every free setting of slices, Ref. [2] and RBF is chosen on the other fold of the material's "
             "kind (`tuning.json`: candidates, scores, choices); barycentric interpolation has none. "
             "Geometric mean over the fold's materials of other / slices (> 1: slices better), and how many "
             "of them slices win.", ""]
    pb = summary["per_budget"]
    meths = [m for m in cfg.methods if m != "slices"]
    lines.append("| kind | materials | n | " + " | ".join(f"{m}/slices MRE (wins) | {m}/slices log-RMSE (wins)"
                                                          for m in meths) + " |")
    lines.append("|---|---|---|" + "---|---|" * len(meths))
    for kd, groups in pb.items():
        for g, budgets in groups.items():
            for n, metrics in budgets.items():
                cellv = []
                for m in meths:
                    for metric in METRICS:
                        r = metrics.get(metric, {}).get(f"{m}/slices")
                        cellv.append(f"{r['geometric_mean']:.2f} ({r['slices_win']}/{r['materials']})" if r else "–")
                lines.append(f"| {kd} | {g} | {int(n):,} | " + " | ".join(cellv) + " |")
    lines += ["", "Chosen settings (tuned on the other fold):", ""]
    for kd, fs in summary["tuning"].items():
        for f, v in fs.items():
            for m, c in v.items():
                if m != "test":
                    lines.append(f"- {kd} fold {f} ({len(v['test'])} materials): {m} "
                                 f"`{json.dumps(c['setting'], sort_keys=True)}` (tuning score {c['score']:.3g})")
    lines += ["", f"Command: `{command}` at commit `{', '.join(commits)}`.", ""]
    return "\n".join(lines)


def cmd_compare(args) -> int:
    """``python -m slicejax.study compare [--config F] [--out DIR] [--json]``."""
    cfg_path = Path(args.config) if args.config else DEFAULT_CONFIG
    cfg = load_config(cfg_path)
    out = Path(args.out) if args.out else DEFAULT_OUT
    command = "python -m slicejax.study compare" + (f" --config {args.config}" if args.config else "") \
        + (f" --out {args.out}" if args.out else "")
    t0 = time.perf_counter()
    _log(f"compare {cfg.name}: {len(cfg.materials)} simulated + {len(cfg.bsdf)} measured materials, "
         f"schemes {list(cfg.schemes)}, methods {list(cfg.methods)} -> {out}")
    if getattr(args, "renders_only", False):
        render_only(cfg, out)
        return 0
    if getattr(args, "report_only", False):
        cells, choice = journaled(cfg, out)
        _log(f"  reports from {len(cells)} journaled cells (nothing computed)")
    else:
        cells, choice = run_compare(cfg, out, progress=not getattr(args, "quiet", False))
    summary = write_outputs(cfg, cells, out, command, choice)
    summary["seconds"] = time.perf_counter() - t0
    if getattr(args, "json", False):
        print(json.dumps({k: summary[k] for k in ("study", "mean_mre_ratio", "samples_ratio", "seconds")}))
    else:
        for g, v in summary["mean_mre_ratio"].items():
            for k, r in v.items():
                print(f"{g:9s} {k:18s} ratio of mean MRE {r['ratio_of_means']:.2f} "
                      f"(mean of ratios {r['mean_of_ratios']:.2f}, median {r['median_of_ratios']:.2f}, "
                      f"geometric mean {r['geometric_mean_of_ratios']:.2f}; {r['cases']} cases)")
        print(f"wrote {out}")
    return 0
