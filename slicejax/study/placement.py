"""``python -m slicejax.study placement``: the placement study (paper Sec. 6.3, Table 1, Fig. 6).

For every material m, azimuthal step a_s, elevation step e_s and budget n the study runs a
simulated adaptive acquisition (Algorithms 1 and 2) and scores its reconstruction:
``err[m, a_s, e_s, n]``, the MRE in percent. From that array :mod:`slicejax.study.tables`
derives Table 1 (Eq. (3)), the comparison with the paper's table and Table 3, and
:mod:`slicejax.study.figures` draws Figs. 6 and 17.

Pieces:

* :class:`StudyConfig`, read from TOML by :func:`load_config` (``configs/placement.toml``,
  ``configs/placement-quick.toml``); every problem is one line naming the file, the key and
  what is allowed (:class:`StudyConfigError`).
* :func:`run_task`: one *task* = one placement x a few budgets x a few materials, a pure
  jitted computation (simulation + reconstruction + MRE). It depends only on the resolved
  configuration (JSON) and the task's indices, so the in-process executor and a
  dask.distributed worker compute bit-identical numbers, and a resumed study computes
  exactly what an uninterrupted one would.
* :func:`run_study`: plans the tasks, skips cells whose n0 exceeds the budget, and runs the
  rest with :func:`slicejax.study.framework.run` (in-process or on a Dask cluster) into a
  :class:`PlacementStore`, which rewrites ``results.h5`` (:mod:`slicejax.io.study_store`)
  atomically after every task, so a kill at any moment leaves the last complete state;
  rerunning resumes and recomputes nothing.

Evaluation modes (docs/decisions.md decision 5): ``full`` scores the whole grid with
:func:`slicejax.pipeline.grid_mre`; ``subset`` scores a seeded random subset of grid points
with :func:`slicejax.reconstruct.pointwise.reconstruct_at` and reports the standard error. The subset is
the same for every cell (common random numbers), so the comparisons Eq. (3) makes between
placements are far more precise than each cell's standard error suggests.
"""

from __future__ import annotations

import functools
import json
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

import slicejax
from slicejax.defaults import DEFAULT_TRANSFORM_REL
from slicejax.errors import Advised, ConfigError, OneLineError
from slicejax.grid import subset_points
from slicejax.io import schema
from slicejax.io.study_store import PLACEMENT_RESULTS
from slicejax.study.framework import (
    SchedulerError,
    Study,
    StudyProgress,
    add_commit,
    adopt_x64,
    executor,
    remote_x64,
    run,
    runtime_attrs,
)

__all__ = [
    "StudyConfigError",
    "StoreMismatch",
    "SchedulerError",
    "PlacementStore",
    "study",
    "EvaluationConfig",
    "StudyConfig",
    "Task",
    "TaskResult",
    "Results",
    "load_config",
    "config_from_json",
    "plan_tasks",
    "run_task",
    "run_study",
    "read_results",
    "DEFAULT_CONFIG",
    "QUICK_CONFIG",
    "DEFAULT_OUT",
    "QUICK_OUT",
]

ROOT = Path(slicejax.__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "configs" / "placement.toml"
QUICK_CONFIG = ROOT / "configs" / "placement-quick.toml"
DEFAULT_OUT = ROOT / "studies" / "placement"
QUICK_OUT = ROOT / "studies" / "placement-quick"
RESULTS = PLACEMENT_RESULTS
# prepared dense references kept in memory in full mode (0.65 GB each on the paper's grid):
# the protocol's ten materials at one a_s, the budget-major order's working set
MAX_FULL_REFERENCES = 10


class StudyConfigError(ConfigError, OneLineError):
    """A study configuration or results file is invalid; the message is one line."""


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class EvaluationConfig:
    """How a cell's reconstruction is scored.

    Attributes:
        mode: "subset" (seeded random subset of grid points, with a standard error) or
            "full" (every grid point, as the paper did).
        n_points: size of the subset (subset mode).
        seed: seed of the subset (numpy ``default_rng``).
        interp: interpolation along slices, "linear" or "pchip".
        theta_step: grid step in theta, degrees (2 in the paper).
        phi_step: grid step in phi, degrees (2 in the paper).
        transform, transform_rel: the value transform of the sampler's decisions and of
            the reconstruction (:mod:`slicejax.transform`); "none" is the paper's method.
    """

    mode: str = "subset"
    n_points: int = 20000
    seed: int = 0
    interp: str = "linear"
    theta_step: float = 2.0
    phi_step: float = 2.0
    transform: str = "none"
    transform_rel: float = DEFAULT_TRANSFORM_REL

    def spec(self):
        from slicejax.transform import TransformSpec

        return TransformSpec(self.transform, self.transform_rel)


@dataclass(frozen=True)
class StudyConfig:
    """A resolved placement study (host side; never passed into jitted code).

    Attributes:
        name: study name (reports).
        description: what the variant is for.
        a_s: azimuthal steps, degrees, each dividing 360.
        e_s: elevation steps, degrees.
        theta_max: maximal elevation, degrees.
        min_step: intervals shorter than this are never split, degrees.
        budgets: sample budgets n, ascending.
        materials: library names.
        material_specs: each material's resolved definition (``MaterialSpec.to_dict``
            without the path), so a changed material file is a configuration change.
        algorithm: Algorithm 1's k, p1, p2.
        evaluation: the scoring.
        material_batch: materials per task (one jitted call maps over them).
        budget_batch: budgets per task.
        batching: "map" (``lax.map``: one compiled program, items in sequence) or "vmap".
        fig6_e_s: e_s of Fig. 6(a) (paper: 14).
        fig6_a_s: a_s of Fig. 6(b) (paper: 20).
        source: the TOML file it came from (not part of the identity of a study).
    """

    name: str
    description: str
    a_s: tuple[float, ...]
    e_s: tuple[float, ...]
    theta_max: float
    min_step: float
    budgets: tuple[int, ...]
    materials: tuple[str, ...]
    material_specs: tuple[dict, ...]
    algorithm: dict
    evaluation: EvaluationConfig
    material_batch: int = 10
    budget_batch: int = 1
    batching: str = "map"
    fig6_e_s: float = 14.0
    fig6_a_s: float = 20.0
    source: str = field(default="", compare=False)

    def to_dict(self) -> dict:
        """The resolved configuration as plain JSON-able data (``source`` left out)."""
        d = asdict(self)
        d.pop("source")
        if d["evaluation"]["transform"] == "none":  # studies from before transforms keep their identity
            del d["evaluation"]["transform"], d["evaluation"]["transform_rel"]
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def placement(self, ia: int, ie: int):
        from slicejax.slices import Placement

        return Placement(e_s=self.e_s[ie], a_s=self.a_s[ia], theta_max=self.theta_max,
                         min_step=self.min_step)

    def grid(self):
        from slicejax.grid import Grid

        ev = self.evaluation
        return Grid(theta_step=ev.theta_step, phi_step=ev.phi_step, theta_max=self.theta_max)


_SCHEMA: dict[str, tuple[str, ...]] = {
    "": ("name", "description", "placement", "budgets", "materials", "algorithm", "evaluation",
         "execution", "figures"),
    "placement": ("a_s", "e_s", "theta_max", "min_step"),
    "budgets": ("values", "min", "max", "count"),
    "materials": ("names",),
    "algorithm": ("k", "p1", "p2"),
    "evaluation": ("mode", "n_points", "seed", "interp", "theta_step", "phi_step", "transform", "transform_rel"),
    "execution": ("material_batch", "budget_batch", "batching"),
    "figures": ("fig6a_e_s", "fig6b_a_s"),
}


def default_materials() -> tuple[str, ...]:
    """The study's default set: the library's ``kurt-*`` materials that are not ``-rot``
    variants (the ten of the paper's Fig. 5, as the library approximates them)."""
    from slicejax.io.materials import library

    return tuple(n for n in library() if n.startswith("kurt-") and "-rot" not in n)


def load_config(path) -> StudyConfig:
    """Read and validate a study TOML file.

    Args:
        path: the file (see ``configs/placement.toml`` for every key).

    Returns:
        The resolved :class:`StudyConfig`.

    Raises:
        StudyConfigError: one line ``FILE: problem`` naming the key and what is allowed.
    """
    path = Path(path)
    return _parse(schema.read_toml(path, "a placement study TOML file", error=StudyConfigError), str(path))


def _parse(data: dict, where: str) -> StudyConfig:
    def fail(msg):
        return StudyConfigError(f"{where}: {msg}")

    for sect, allowed in _SCHEMA.items():
        tab = data if sect == "" else data.get(sect, {})
        if not isinstance(tab, dict):
            raise fail(f"[{sect}] must be a table (allowed keys: {', '.join(allowed)})")
        for k in tab:
            if k not in allowed:
                name = k if sect == "" else f"{sect}.{k}"
                raise fail(f"unknown key {name} (allowed: {', '.join(allowed)})")

    def get(sect, key, default):
        return data.get(sect, {}).get(key, default)

    def number(sect, key, v, lo=None, hi=None, integer=False, lo_open=False):
        return schema.number(where, f"{sect}.{key}", v, lo=lo, hi=hi, integer=integer, lo_open=lo_open,
                             error=StudyConfigError)

    def number_list(sect, key, default, **kw):
        v = get(sect, key, default)
        if isinstance(v, int | float) and not isinstance(v, bool):
            v = [v]
        if not isinstance(v, list) or not v:
            raise fail(f"{sect}.{key} = {v!r} must be a non-empty list of numbers")
        out = [number(sect, key, x, **kw) for x in v]
        if len(set(out)) != len(out):
            raise fail(f"{sect}.{key} = {v!r} has repeated values")
        return sorted(out)

    name = data.get("name", Path(where).stem)
    description = data.get("description", "")
    if not isinstance(name, str) or not isinstance(description, str):
        raise fail("name and description must be strings")

    theta_max = number("placement", "theta_max", get("placement", "theta_max", 80.0), 0, 90,
                       lo_open=True)
    if theta_max >= 90:
        raise fail(f"placement.theta_max = {theta_max:g} must be < 90 degrees")
    min_step = number("placement", "min_step", get("placement", "min_step", 0.5), 0, lo_open=True)
    a_s = number_list("placement", "a_s", [12, 20, 36, 60, 180], lo=0, hi=360, lo_open=True)
    for a in a_s:
        if abs(360.0 / a - round(360.0 / a)) > 1e-9:
            raise fail(f"placement.a_s = {a:g} does not divide 360 degrees (allowed: divisors "
                       "of 360, e.g. 12, 20, 36, 60, 180)")
    e_s = number_list("placement", "e_s", [6, 8, 10, 12, 14, 16, 20, 28], lo=0, hi=theta_max,
                      lo_open=True)

    b = data.get("budgets", {})
    if "values" in b and any(k in b for k in ("min", "max", "count")):
        raise fail("give budgets.values or budgets.min/max/count, not both")
    if "values" in b:
        budgets = number_list("budgets", "values", None, lo=1, integer=True)
    else:
        lo = number("budgets", "min", b.get("min", 55), lo=1, integer=True)
        hi = number("budgets", "max", b.get("max", 354061), lo=1, integer=True)
        count = number("budgets", "count", b.get("count", 50), lo=1, integer=True)
        if hi < lo:
            raise fail(f"budgets.max = {hi} must be >= budgets.min = {lo}")
        budgets = log_budgets(lo, hi, count)

    names = get("materials", "names", None)
    if names is None:
        names = list(default_materials())
    if not isinstance(names, list) or not names or not all(isinstance(x, str) for x in names):
        raise fail(f"materials.names = {names!r} must be a non-empty list of library names")
    if len(set(names)) != len(names):
        raise fail(f"materials.names = {names!r} has repeated names")
    from slicejax.io.materials import library

    lib = library()
    for nm in names:
        if nm not in lib:
            raise fail(f"materials.names: {nm!r} is not in the material library "
                       f"(`slicejax materials` lists {len(lib)} names)")
    specs = []
    for nm in names:
        d = lib[nm].to_dict()
        d.pop("path", None)
        specs.append(d)

    algo = {
        "k": number("algorithm", "k", get("algorithm", "k", 0.9), 0, 1),
        "p1": number("algorithm", "p1", get("algorithm", "p1", 5), 0, integer=True),
        "p2": number("algorithm", "p2", get("algorithm", "p2", 5), 0, integer=True),
    }
    if algo["p1"] + algo["p2"] == 0:
        raise fail("algorithm.p1 + algorithm.p2 must be > 0")

    ev = data.get("evaluation", {})
    mode = ev.get("mode", "subset")
    if mode not in ("subset", "full"):
        raise fail(f"evaluation.mode = {mode!r} is not allowed (allowed: subset, full)")
    interp = ev.get("interp", "linear")
    if interp not in ("linear", "pchip"):
        raise fail(f"evaluation.interp = {interp!r} is not allowed (allowed: linear, pchip)")
    t_step = number("evaluation", "theta_step", ev.get("theta_step", 2.0), 0, lo_open=True)
    p_step = number("evaluation", "phi_step", ev.get("phi_step", 2.0), 0, lo_open=True)
    if abs(theta_max / t_step - round(theta_max / t_step)) > 1e-9:
        raise fail(f"evaluation.theta_step = {t_step:g} must divide placement.theta_max = {theta_max:g}")
    if abs(360.0 / p_step - round(360.0 / p_step)) > 1e-9:
        raise fail(f"evaluation.phi_step = {p_step:g} does not divide 360 degrees")
    n_grid = (round(theta_max / t_step) + 1) ** 2 * round(360.0 / p_step) ** 2
    n_points = number("evaluation", "n_points", ev.get("n_points", 20000), 2, n_grid, integer=True)
    seed = number("evaluation", "seed", ev.get("seed", 0), 0, integer=True)
    transform = ev.get("transform", "none")
    if transform not in ("none", "log"):
        raise fail(f"evaluation.transform = {transform!r} is not allowed (allowed: none, log)")
    t_rel = number("evaluation", "transform_rel", ev.get("transform_rel", DEFAULT_TRANSFORM_REL), 0, 1e3,
                   lo_open=True)
    evaluation = EvaluationConfig(mode=mode, n_points=n_points, seed=seed, interp=interp,
                                  theta_step=t_step, phi_step=p_step, transform=transform,
                                  transform_rel=float(t_rel))

    # full mode holds one dense reference (650 MB) at a time: one cell per task by default
    mb = number("execution", "material_batch",
                get("execution", "material_batch", 1 if mode == "full" else len(names)), 1, integer=True)
    bb = number("execution", "budget_batch", get("execution", "budget_batch", 1), 1, integer=True)
    batching = get("execution", "batching", "map")
    if batching not in ("map", "vmap"):
        raise fail(f"execution.batching = {batching!r} is not allowed (allowed: map, vmap)")
    if mode == "full" and (mb != 1 or bb != 1):
        raise fail("evaluation.mode = 'full' scores one cell at a time: set "
                   "execution.material_batch = 1 and execution.budget_batch = 1")

    f6e = number("figures", "fig6a_e_s", get("figures", "fig6a_e_s", 14.0), 0, lo_open=True)
    f6a = number("figures", "fig6b_a_s", get("figures", "fig6b_a_s", 20.0), 0, lo_open=True)
    return StudyConfig(
        name=name, description=description.strip(), a_s=tuple(a_s), e_s=tuple(e_s),
        theta_max=theta_max, min_step=min_step, budgets=tuple(budgets), materials=tuple(names),
        material_specs=tuple(specs), algorithm=algo, evaluation=evaluation, material_batch=mb,
        budget_batch=bb, batching=batching, fig6_e_s=f6e, fig6_a_s=f6a, source=where,
    )


def log_budgets(lo: int, hi: int, count: int) -> list[int]:
    """``count`` log-spaced integer budgets from ``lo`` to ``hi`` (both included; rounding
    can merge neighbours at the low end, so fewer may come back)."""
    if count == 1:
        return [int(lo)]
    return sorted(set(int(round(x)) for x in np.geomspace(lo, hi, count)))


def config_from_json(text: str) -> StudyConfig:
    """Rebuild a :class:`StudyConfig` from :meth:`StudyConfig.to_json` (what results files
    and Dask tasks carry: no file system access to configs/ needed)."""
    d = json.loads(text)
    d["evaluation"] = EvaluationConfig(**d["evaluation"])
    for k in ("a_s", "e_s", "budgets", "materials", "material_specs"):
        d[k] = tuple(d[k])
    return StudyConfig(**d)


# --------------------------------------------------------------------------- the cell computation


class Task(NamedTuple):
    """One unit of work: placement (ia, ie) x budgets ib x materials im (indices)."""

    ia: int
    ie: int
    ib: tuple[int, ...]
    im: tuple[int, ...]


class TaskResult(NamedTuple):
    """A task's cells, arrays shaped (len(im), len(ib)).

    Attributes:
        err: MRE in percent.
        se: its standard error in percent (0 in full mode).
        n_used: samples actually measured (< n where the placement ran out of candidates).
        exhausted: the sampler ran out of candidates before n.
        seconds: wall-clock seconds of the task; cpu_seconds: process CPU seconds.
        compile_seconds: CPU seconds of that spent compiling (the first task of a placement
            in a process).
    """

    task: Task
    err: np.ndarray
    se: np.ndarray
    n_used: np.ndarray
    exhausted: np.ndarray
    seconds: float
    cpu_seconds: float
    compile_seconds: float
    capacity: int = 0  # U: samples the placement can reach (the sampler's work grows with it)


def _build(spec: dict):
    """The JAX model of a resolved material definition (from the configuration itself, so a
    Dask worker needs no access to configs/materials)."""
    from slicejax.io.materials import MaterialSpec

    return MaterialSpec(name=spec["name"], model=spec["model"], params=spec["params"],
                        gamma_deg=spec["gamma_deg"], source=spec["source"],
                        description=spec["description"]).build()


def _brdf_groups(specs, idx):
    """Stack the BRDFs of materials ``idx`` into PyTrees with a leading material axis, one
    per structure; returns [(positions in idx, stacked BRDF)]. Models with lobes (Kurt) are
    padded to their class's largest lobe count in the group by
    :func:`slicejax.models.schema.pad_lobes` (weight-0 lobes: bit-identical values)."""
    import jax
    import jax.numpy as jnp

    from slicejax.models.schema import lobe_count, pad_lobes

    models = [_build(specs[i]) for i in idx]
    lobes: dict[type, int] = {}
    for m in models:
        lobes[type(m)] = max(lobes.get(type(m), 0), lobe_count(m))
    models = [pad_lobes(m, lobes[type(m)]) for m in models]
    groups: dict[Any, list[int]] = {}
    for j, m in enumerate(models):
        leaves, tdef = jax.tree.flatten(m)
        sig = (str(tdef), tuple((x.shape, str(x.dtype)) for x in leaves))
        groups.setdefault(sig, []).append(j)
    out = []
    for pos in groups.values():
        stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *[models[j] for j in pos])
        out.append((pos, stacked))
    return out


def _subset_terms(ref, rec):
    """(MRE %, its standard error %) over the subset points: the clustered ratio estimator
    :func:`slicejax.metrics.subset_mre`."""
    from slicejax.metrics import subset_mre

    return subset_mre(ref, rec)


def _cells(geom, dirs_rad, pg, ref, brdfs, targets, n, *, chunk, interp, batching):
    """The cells of one task: materials x budgets (pure; jit it). Each cell is one
    :func:`slicejax.sampling.run` of the material's model, evaluated ``chunk`` pending
    samples at a time.

    Args:
        geom: the placement's sampler geometry (shared by its budgets).
        dirs_rad: (U, 4) canonical direction pairs in radians.
        pg: point geometry of the subset points.
        ref: (M, Q, 3) reference values at the subset points (1/sr).
        brdfs: stacked BRDF PyTree, leading axis M.
        targets: (B, P) cumulative targets of each budget; n: (B,) budgets.

    Returns:
        (mre %, se %, samples used, exhausted), each (M, B).

    ``batching = "map"`` runs the cells one after another inside the compiled program
    (``lax.map``); ``"vmap"`` vectorises them. map is the default: under vmap every cell's
    loop runs as long as the longest one's, and a ``lax.cond`` in the sampler becomes a
    select that runs both branches. On a GPU vmap's width may pay.
    """
    import jax
    from jax import lax

    from slicejax import sampling
    from slicejax.reconstruct import pointwise
    from slicejax.transform import ValueTransform

    def one(brdf, ref_m, tg, nn):
        st = sampling.run(sampling.Sampler(geom, tg, nn), sampling.ModelMeasure(brdf, dirs_rad), chunk,
                          dirs_rad.dtype)
        tf = None if geom.transform.kind == "none" else ValueTransform(st.offset, geom.transform.kind)
        rec = pointwise.reconstruct_at(pg, st.measured, st.values, interp, tf)
        mre, se = _subset_terms(ref_m, rec.astype(ref_m.dtype))
        return mre, se, st.measured.sum(), st.exhausted

    if batching == "vmap":
        return jax.vmap(jax.vmap(one, (None, None, 0, 0)), (0, 0, None, None))(brdfs, ref, targets, n)

    def per_material(args):
        brdf, ref_m = args
        return lax.map(lambda a: one(brdf, ref_m, a[0], a[1]), (targets, n))

    return lax.map(per_material, (brdfs, ref))


EVAL_CHUNK = 2048
"""BRDF evaluations per pass over a pending batch: a batch of b samples costs
ceil(b / 2048) * 2048 evaluations (about 4 ms each pass for a Kurt model on one CPU core),
close to b without a recompilation per batch size."""


class _Placed(NamedTuple):
    """What the tasks of one placement share.

    Attributes:
        structure: the slice structure.
        geom: the sampler geometry, with one static top-k bound (the largest feasible
            budget's) so that one compilation serves all the placement's budgets.
        dirs: (U, 4) canonical direction pairs, radians (the models' input).
        points: point geometry of the subset points (subset mode), else None.
        chunk: model evaluations per pass over a pending batch.
    """

    structure: Any
    geom: Any
    dirs: Any
    points: Any
    chunk: int

    def schedules(self, budgets, algo: dict) -> tuple[np.ndarray, np.ndarray]:
        """(B, P) cumulative targets and (B,) budgets of the sampler of each budget."""
        from slicejax import sampling

        n0 = self.structure.n0
        return np.stack([sampling.schedule(b, n0, **algo) for b in budgets]), np.asarray(budgets, np.int64)

    def sampler(self, targets, n):
        """The sampler of one budget (``targets`` and ``n`` from :meth:`schedules`)."""
        import jax.numpy as jnp

        from slicejax import sampling

        return sampling.Sampler(self.geom, jnp.asarray(targets), jnp.asarray(n))


class _StudyContext:
    """Per-process state of one study: materials, subset points and references, and the
    last placement's geometry (tasks arrive placement by placement)."""

    def __init__(self, cfg: StudyConfig):
        self.cfg = cfg
        self._placement_key = None
        self._placement = None
        self._groups: dict[tuple, list] = {}
        self._subset = None
        self._ref: dict[int, np.ndarray] = {}

    def subset_dirs(self) -> np.ndarray:
        """(Q, 4) subset direction pairs, degrees, sorted by grid index."""
        if self._subset is None:
            self._subset = subset_points(self.cfg.grid(), self.cfg.evaluation.n_points,
                                         self.cfg.evaluation.seed)
        return self._subset

    def ref(self, im: int) -> np.ndarray:
        if im not in self._ref:
            from slicejax.brdf import evaluate

            self._ref[im] = evaluate(_build(self.cfg.material_specs[im]), self.subset_dirs())
        return self._ref[im]

    def groups(self, im: tuple[int, ...]):
        if im not in self._groups:
            self._groups[im] = [([im[j] for j in pos], b)
                                for pos, b in _brdf_groups(self.cfg.material_specs, list(im))]
        return self._groups[im]

    def placement(self, ia: int, ie: int) -> _Placed:
        """The inputs of placement (ia, ie), kept until another placement is asked for."""
        if self._placement_key != (ia, ie):
            import jax.numpy as jnp

            from slicejax import sampling
            from slicejax.reconstruct import pointwise
            from slicejax.slices import build_structure

            self._placement = None  # free the previous placement's arrays first
            cfg = self.cfg
            st = build_structure(cfg.placement(ia, ie))
            feasible = [b for b in cfg.budgets if b >= st.n0]
            algo = cfg.algorithm
            # one static top-k bound per placement (the largest budget's): one compilation
            # serves all its budgets; results do not depend on the bound (sampling.select_top)
            cap = sampling.batch_cap_for(sampling.schedule(max(feasible), st.n0, **algo), st.n0) if feasible else 1
            geom = sampling.geometry(st, cap, cfg.evaluation.spec())
            dtype = jnp.zeros(()).dtype
            dirs = jnp.asarray(np.deg2rad(st.dirs), dtype)
            pg = None
            if cfg.evaluation.mode == "subset":
                pg = pointwise.point_geometry(st, self.subset_dirs())
            self._placement = _Placed(st, geom, dirs, pg, min(EVAL_CHUNK, cap))
            self._placement_key = (ia, ie)
        return self._placement


_contexts: dict[str, _StudyContext] = {}
_lock = threading.RLock()
"""Serialises tasks within a process: the context caches one placement at a time, and
threads of one process share one CPU pool anyway (a Dask worker is best run with one thread;
scale with worker processes)."""


def _context(cfg_json: str) -> _StudyContext:
    ctx = _contexts.get(cfg_json)
    if ctx is None:
        _contexts.clear()  # one study per process at a time
        ctx = _contexts[cfg_json] = _StudyContext(config_from_json(cfg_json))
    return ctx


def run_task(cfg_json: str, task: Task, x64: bool | None = None) -> TaskResult:
    """Compute one task's cells. Pure function of (configuration, task): the in-process
    executor and Dask workers call exactly this.

    Args:
        cfg_json: :meth:`StudyConfig.to_json`.
        task: which placement, budgets and materials.
        x64: the float64 setting of the submitting process (a fresh Dask worker process
            adopts it so both compute in the same precision); None keeps this process's.
    """
    with _lock:
        adopt_x64(x64)
        return _run_task(cfg_json, task)


def _run_task(cfg_json: str, task: Task) -> TaskResult:
    import jax
    import jax.numpy as jnp

    t0, c0 = time.perf_counter(), time.process_time()
    ctx = _context(cfg_json)
    cfg = ctx.cfg
    pc = ctx.placement(task.ia, task.ie)
    st, geom, dirs = pc.structure, pc.geom, pc.dirs
    budgets = [cfg.budgets[i] for i in task.ib]
    from slicejax import pipeline, sampling

    tg, nn = pc.schedules(budgets, cfg.algorithm)
    M, B = len(task.im), len(budgets)
    err = np.full((M, B), np.nan)
    se = np.full((M, B), np.nan)
    used = np.zeros((M, B), np.int64)
    exh = np.zeros((M, B), bool)
    compile_s = 0.0
    pos_of = {m: j for j, m in enumerate(task.im)}
    if cfg.evaluation.mode == "subset":
        for ims, brdfs in ctx.groups(tuple(task.im)):
            ref = jnp.asarray(np.stack([ctx.ref(m) for m in ims]))
            args = (geom, dirs, pc.points, ref, brdfs, jnp.asarray(tg), jnp.asarray(nn))
            f, dt = _compiled("cells", args, dict(chunk=pc.chunk, interp=cfg.evaluation.interp,
                                                  batching=cfg.batching))
            compile_s += dt
            r = [np.asarray(x) for x in f(*args)]
            for j, m in enumerate(ims):
                p = pos_of[m]
                err[p], se[p], used[p], exh[p] = r[0][j], r[1][j], r[2][j], r[3][j]
    else:
        grid = cfg.grid()
        for ims, brdfs in ctx.groups(tuple(task.im)):
            for j, m in enumerate(ims):
                brdf = jax.tree.map(lambda x, j=j: x[j], brdfs)
                ref = _full_prepared(cfg, m, st.placement)
                measure = sampling.ModelMeasure(brdf, dirs)
                for k in range(B):
                    args = (pc.sampler(tg[k], nn[k]), measure)
                    f, dt = _compiled("run", args, dict(chunk=pc.chunk, dtype=dirs.dtype))
                    compile_s += dt
                    s = f(*args)
                    tf = pipeline.value_transform(geom.transform, s)
                    mre, _ = pipeline.grid_mre(st.placement, s.measured, s.values, ref, grid,
                                               cfg.evaluation.interp, tf)
                    p = pos_of[m]
                    err[p, k], se[p, k] = mre, 0.0
                    used[p, k], exh[p, k] = int(np.asarray(s.measured).sum()), bool(s.exhausted)
    return TaskResult(task, err, se, used, exh, time.perf_counter() - t0,
                      time.process_time() - c0, compile_s, st.n_samples)


_executables: dict = {}


def _compiled(name: str, args, static: dict):
    """The compiled executable of ``_cells`` / :func:`slicejax.sampling.run` for these argument shapes
    (ahead-of-time, so the compile time can be reported apart from the run time), and the
    CPU seconds spent compiling it now (0 when it was already compiled in this process; the
    persistent compilation cache makes a recompile in a new process cheap)."""
    import jax

    leaves, tdef = jax.tree.flatten(args)
    key = (name, str(tdef), tuple(sorted(static.items())),
           tuple((getattr(x, "shape", ()), str(getattr(x, "dtype", type(x)))) for x in leaves),
           bool(jax.config.jax_enable_x64))
    exe = _executables.get(key)
    if exe is not None:
        return exe, 0.0
    if len(_executables) > 64:  # more than a study's placements: they recur in full mode
        _executables.clear()
    t = time.process_time()
    if name == "cells":
        fn = _cells
    else:
        from slicejax.sampling import run as fn
    exe = jax.jit(fn, static_argnames=tuple(static)).lower(*args, **static).compile()
    _executables[key] = exe
    return exe, time.process_time() - t


@lru_cache(maxsize=1)
def _full_reference_cached(name: str, fingerprint: str, grid_key: tuple):
    from slicejax.grid import Grid
    from slicejax.io.reference import reference_grid
    from slicejax.io.sources import resolve

    return reference_grid(resolve(material=name), Grid(*grid_key), progress=True)


def _full_reference(cfg: StudyConfig, im: int):
    g = cfg.grid()
    spec = cfg.material_specs[im]
    return _full_reference_cached(spec["name"], json.dumps(spec, sort_keys=True),
                                  (g.theta_step, g.phi_step, g.theta_max))


_prepared: OrderedDict = OrderedDict()


def _full_prepared(cfg: StudyConfig, im: int, placement):
    """The material's dense reference prepared for the grid kernel of this placement; the
    last MAX_FULL_REFERENCES are kept. The layout depends on a_s, not e_s, so in budget-major
    order each material is reordered once per (budget, a_s) instead of once per cell."""
    from slicejax import pipeline
    from slicejax import reconstruct as rec

    g = cfg.grid()
    spec = cfg.material_specs[im]
    layout = rec.prepared_layout_key(pipeline.recon_geometry(placement, g))
    key = (json.dumps(spec, sort_keys=True), g.theta_step, g.phi_step, g.theta_max,
           layout if layout is not None else f"gather-{placement.a_s:g}")
    if key in _prepared:
        _prepared.move_to_end(key)
        return _prepared[key]
    while len(_prepared) >= MAX_FULL_REFERENCES:
        _prepared.popitem(last=False)  # free before the next 0.65 GB arrives
    _prepared[key] = pipeline.prepare_reference(placement, _full_reference(cfg, im), g)
    return _prepared[key]


# --------------------------------------------------------------------------- results file


@dataclass
class Results:
    """The study's arrays (index order m, a_s, e_s, budget) and metadata.

    ``err``/``se`` are NaN where a cell is not done or skipped; ``skipped[a, e, b]`` marks
    the placements whose n0 exceeds the budget (no acquisition possible).
    """

    config: StudyConfig
    err: np.ndarray
    se: np.ndarray
    n_used: np.ndarray
    exhausted: np.ndarray
    done: np.ndarray
    skipped: np.ndarray
    n0: np.ndarray
    task_seconds: np.ndarray  # (A, E, B): wall seconds spent on the cells, summed over materials
    task_cpu: np.ndarray  # (A, E, B): CPU seconds, same
    task_compile: np.ndarray  # (A, E, B): CPU seconds of compilation among task_cpu
    capacity: np.ndarray  # (A, E): U, reachable samples of each placement (0: never built)
    attrs: dict = field(default_factory=dict)

    @classmethod
    def empty(cls, cfg: StudyConfig, n0: np.ndarray) -> Results:
        M, A, E, B = len(cfg.materials), len(cfg.a_s), len(cfg.e_s), len(cfg.budgets)
        skipped = n0[:, :, None] > np.asarray(cfg.budgets)[None, None, :]
        nan = np.full((M, A, E, B), np.nan)
        return cls(cfg, nan.copy(), nan.copy(), np.full((M, A, E, B), -1, np.int64),
                   np.zeros((M, A, E, B), bool), np.broadcast_to(skipped, (M, A, E, B)).copy(),
                   skipped, n0, np.zeros((A, E, B)), np.zeros((A, E, B)), np.zeros((A, E, B)),
                   np.zeros((A, E), np.int64))

    @property
    def complete(self) -> bool:
        return bool(self.done.all())

    def absorb(self, r: TaskResult) -> None:
        t = r.task
        ib, im = np.asarray(t.ib), np.asarray(t.im)
        sel = np.ix_(im, [t.ia], [t.ie], ib)
        shape = (len(im), 1, 1, len(ib))
        self.err[sel] = r.err.reshape(shape)
        self.se[sel] = r.se.reshape(shape)
        self.n_used[sel] = r.n_used.reshape(shape)
        self.exhausted[sel] = r.exhausted.reshape(shape)
        self.done[sel] = True
        self.capacity[t.ia, t.ie] = r.capacity
        # a task's time is shared by its budgets (for cost accounting; summed over materials)
        for k in ib:
            self.task_seconds[t.ia, t.ie, k] += r.seconds / len(ib)
            self.task_cpu[t.ia, t.ie, k] += r.cpu_seconds / len(ib)
            self.task_compile[t.ia, t.ie, k] += r.compile_seconds / len(ib)

    def arrays(self) -> dict:
        """The arrays as :func:`slicejax.io.study_store.write_placement` takes them."""
        return {k: getattr(self, k) for k in ("err", "se", "n_used", "exhausted", "done", "skipped", "n0",
                                              "capacity", "task_seconds", "task_cpu", "task_compile")}

    def write(self, path) -> None:
        """Write ``results.h5`` atomically (:func:`slicejax.io.study_store.write_placement`)."""
        from slicejax.io.study_store import write_placement

        cfg = self.config
        write_placement(path, self.arrays(), config_json=cfg.to_json(), evaluation_mode=cfg.evaluation.mode,
                        a_s=cfg.a_s, e_s=cfg.e_s, budgets=cfg.budgets, materials=cfg.materials, attrs=self.attrs)


def read_results(path) -> Results:
    """Read a placement ``results.h5`` (or the one in a folder).

    Raises:
        StudyConfigError: the file is missing or not a study results file.
    """
    from slicejax.io.study_store import read_placement

    config_json, arr, attrs = read_placement(path, error=StudyConfigError)
    try:
        cfg = config_from_json(config_json)
    except (KeyError, TypeError, ValueError) as e:
        raise StudyConfigError(f"{path}: not a placement-study results file ({e})") from None
    return Results(cfg, arr["err"], arr["se"], arr["n_used"], arr["exhausted"], arr["done"], arr["skipped"],
                   arr["n0"], arr["task_seconds"], arr["task_cpu"], arr["task_compile"], arr["capacity"], attrs)


# --------------------------------------------------------------------------- planning and running


def placement_n0(cfg: StudyConfig) -> np.ndarray:
    """(A, E) number of slice intersections of each placement (cheap closed form checked
    against build_structure in the tests: counting needs no full structure)."""
    from slicejax.slices import Placement

    out = np.zeros((len(cfg.a_s), len(cfg.e_s)), np.int64)
    for ia, a in enumerate(cfg.a_s):
        for ie, e in enumerate(cfg.e_s):
            out[ia, ie] = n0_of(Placement(e_s=e, a_s=a, theta_max=cfg.theta_max, min_step=cfg.min_step))
    return out


def n0_of(placement) -> int:
    """Distinct intersection samples of a placement (docs/decisions.md decision 1), counted on the
    intersections alone (milliseconds, where build_structure of a dense placement takes
    seconds)."""
    from slicejax.slices import _canonical_keys, elevations

    elev = elevations(placement.e_s, placement.theta_max)
    a_n = placement.a_n
    half_n = 2 * a_n  # phi positions in steps of a_s / 2
    pts = np.array([(i, v) for v in range(half_n) for i in range(half_n) if (i + v) % 2 == 0])
    E = len(elev)
    ti = np.arange(E)[:, None, None]
    tv = np.arange(E)[None, :, None]
    keys = _canonical_keys(ti, pts[None, None, :, 0], tv, pts[None, None, :, 1], half_n, E)
    return int(len(np.unique(keys)))


def plan_tasks(cfg: StudyConfig, n0: np.ndarray) -> list[Task]:
    """All tasks of the study (skipped cells are in none), placement by placement (so a
    process builds each placement's structure once), budgets ascending."""
    tasks = []
    M = len(cfg.materials)
    for ia in range(len(cfg.a_s)):
        for ie in range(len(cfg.e_s)):
            ib_all = [k for k, b in enumerate(cfg.budgets) if b >= n0[ia, ie]]
            for s in range(0, len(ib_all), cfg.budget_batch):
                ib = tuple(ib_all[s:s + cfg.budget_batch])
                for t in range(0, M, cfg.material_batch):
                    tasks.append(Task(ia, ie, ib, tuple(range(t, min(t + cfg.material_batch, M)))))
    if cfg.evaluation.mode == "full":
        # budget-major, materials innermost: an interrupted run leaves whole budgets (every
        # placement and material: Table 1 rows) done, cheapest first, and each placement is
        # built once per budget; the prepared references stay in memory (_full_prepared)
        tasks.sort(key=lambda t: (t.ib, t.ia, t.ie, t.im))
    return tasks


def _task_done(res: Results, t: Task) -> bool:
    return bool(res.done[np.ix_(list(t.im), [t.ia], [t.ie], list(t.ib))].all())


def _task_weight(cfg: StudyConfig, t: Task, n0) -> float:
    """Relative cost of a task for the time-left estimate: the sampler's work grows with the
    number of reachable samples, which grows like n0 (U / n0 is 60-160 over the paper's
    grid), plus a per-cell constant for reconstruction and scoring."""
    return len(t.im) * len(t.ib) * (float(n0[t.ia, t.ie]) + 2000.0)


class StoreMismatch(Advised, StudyConfigError):
    """An existing results.h5 belongs to another study: ``advice`` is "configuration" or
    "precision" (the CLI says how to go on)."""


class PlacementStore:
    """The framework's store of a placement study: ``out/results.h5``, resumed when its
    configuration (and precision) equal this one's, rewritten atomically after every task."""

    def __init__(self, cfg: StudyConfig, out, n0: np.ndarray, restart: bool = False, quiet: bool = False):
        import jax

        self.path = Path(out) / RESULTS
        x64 = bool(jax.config.jax_enable_x64)
        if self.path.is_file() and not restart:
            res = read_results(self.path)
            diff = _config_diff(res.config.to_dict(), cfg.to_dict())
            if diff:
                raise StoreMismatch(f"{self.path} was made with a different configuration ({diff})",
                                    "configuration")
            if bool(res.attrs.get("x64", False)) != x64:
                raise StoreMismatch(f"{self.path} was computed with jax_enable_x64={res.attrs.get('x64')}, "
                                    f"this process has {x64}", "precision")
            if res.attrs.get("slicejax_version") != slicejax.__version__ and not quiet:
                print(f"placement: note: {self.path} was written by slicejax {res.attrs.get('slicejax_version')}, "
                      f"this is {slicejax.__version__}", file=sys.stderr)
        else:
            res = Results.empty(cfg, n0)
        self.res = res

    def done(self, t: Task) -> bool:
        return _task_done(self.res, t)

    def begin(self, todo) -> None:
        """Record which code computes the cells: a resume that computes nothing leaves the file
        as it is; one that adds cells appends its commit to ``git_commits``."""
        res = self.res
        if todo or "git_commit" not in res.attrs:
            rt = runtime_attrs()
            commits = add_commit(res.attrs.get("git_commits") or res.attrs.get("git_commit"), rt["git_commit"])
            if commits:
                rt["git_commits"] = commits
            res.attrs.update(rt)
            res.attrs.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%S"))
            res.write(self.path)

    def put(self, t: Task, r: TaskResult) -> None:
        self.res.absorb(r)
        self.res.attrs["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S")
        self.res.write(self.path)

    def close(self) -> None:
        pass


def _label(cfg: StudyConfig, t: Task) -> str:
    return (f"a_s={cfg.a_s[t.ia]:g} e_s={cfg.e_s[t.ie]:g} n={cfg.budgets[t.ib[0]]}"
            + (f"..{cfg.budgets[t.ib[-1]]}" if len(t.ib) > 1 else ""))


def study(cfg: StudyConfig, n0: np.ndarray, x64: bool | None = None) -> Study:
    """The placement study as the framework runs it (``x64``: the precision a Dask worker
    adopts; None keeps the computing process's)."""
    return Study(name="placement", tasks=plan_tasks(cfg, n0),
                 compute=functools.partial(run_task, cfg.to_json(), x64=x64),
                 cells=lambda t: len(t.im) * len(t.ib), weight=lambda t: _task_weight(cfg, t, n0),
                 label=lambda t, r: _label(cfg, t), unit="cells")


def _config_diff(a: dict, b: dict, prefix: str = "") -> str | None:
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            d = _config_diff(va, vb, f"{prefix}{k}.")
            if d:
                return d
        elif va != vb:
            def short(v):
                s = json.dumps(v)
                return s if len(s) < 60 else s[:57] + "..."
            return f"{prefix}{k}: file has {short(va)}, config has {short(vb)}"
    return None


def run_study(cfg: StudyConfig, out, scheduler=None, restart: bool = False, quiet: bool = False,
              stop_after: int | None = None, on_task=None) -> dict:
    """Run (or resume) a study into ``out/results.h5`` (:func:`slicejax.study.framework.run`
    with a :class:`PlacementStore`).

    Args:
        cfg: the configuration.
        out: output folder (created).
        scheduler: None for in-process execution; a dask.distributed scheduler address
            ("tcp://host:8786") or a ``distributed.Client`` to run the tasks on a cluster.
        restart: discard an existing results.h5 instead of resuming it.
        quiet: no progress lines.
        stop_after: stop after this many tasks (tests simulate an interruption with it).
        on_task: called with each TaskResult after it is written (tests).

    Returns:
        A summary: tasks run, cells done/total/skipped, seconds, cpu_seconds, complete.

    Raises:
        StoreMismatch: the existing results.h5 was made with another configuration or
            precision (one line naming the first difference).
        SchedulerError: dask.distributed is missing or the scheduler cannot be reached.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n0 = placement_n0(cfg)
    runner = executor(scheduler)
    store = PlacementStore(cfg, out, n0, restart=restart, quiet=quiet)
    res, path = store.res, store.path
    st = study(cfg, n0, x64=remote_x64(runner))
    M = len(cfg.materials)
    total = M * int((~res.skipped).sum())
    todo = [t for t in st.tasks if not store.done(t)]
    if stop_after is not None:
        todo = todo[:stop_after]
    store.begin(todo)
    prog = StudyProgress(st, store.done, quiet or not todo, total_cells=total,
                         done_cells=int((res.done & ~res.skipped[None]).sum()))
    if not quiet and not todo:
        print(f"placement: {path}: all {total} cells done, nothing to compute", file=sys.stderr)
    ran = run(st, store, runner, progress=prog, stop_after=stop_after, begin=False,
              on_result=None if on_task is None else lambda t, r: on_task(r))
    return {
        "results": str(path),
        "tasks_run": ran.tasks_run,
        "tasks_total": len(st.tasks),
        "cells_done": int((res.done & ~res.skipped[None]).sum()),
        "cells_total": total,
        "cells_skipped": int(res.skipped.sum()) * M,
        "complete": res.complete,
        "seconds": ran.seconds,
        "cpu_seconds": ran.cpu_seconds,
    }
