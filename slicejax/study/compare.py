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
import hashlib
import json
import math
import os
import sys
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

import slicejax
from slicejax.cli import UserError
from slicejax.defaults import DEFAULT_INTERP

__all__ = ["CompareConfig", "CompareConfigError", "load_config", "run_compare", "summarize", "cmd_compare",
           "DEFAULT_CONFIG", "DEFAULT_OUT", "METHODS"]

ROOT = Path(slicejax.__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "configs" / "compare.toml"
DEFAULT_OUT = ROOT / "studies" / "compare"
METHODS = ("slices", "ref2", "barycentric", "rbf")
LABELS = {"slices": "Ours (slices)", "ref2": "Ref. [2]", "barycentric": "Baryc.", "rbf": "RBF"}
PAPER = {"mean_mre_ratio": {"barycentric/slices": 7.5, "rbf/slices": 3.9}, "fewer_samples": "2-5x"}


class CompareConfigError(UserError):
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
        interp: interpolation along slices ("linear" or "pchip").
        algorithm: Algorithm 1's k, p1, p2.
        rbf: RBF kernel, shape, transform.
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
    algorithm: dict = field(default_factory=lambda: {"k": 0.9, "p1": 5, "p2": 5})
    rbf: dict = field(default_factory=dict)
    theta_step: float = 2.0
    phi_step: float = 2.0
    render_materials: tuple[str, ...] = ()
    render_scheme: int = 14
    render_size: int = 128

    @property
    def schemes(self) -> tuple[int, ...]:
        return tuple(sorted(set(self.curve_schemes) | set(self.table_schemes)))

    def fingerprint(self, method: str) -> str:
        """Hash of what one method's cells depend on: the evaluation grid, and for slices /
        Ref. [2] the interpolation, Algorithm 1's parameters and the placement table's
        content (with its paper fallback), for RBF its kernel settings. Adding materials or
        budgets, or changing another method's settings, recomputes nothing."""
        from slicejax.io.tables import PAPER_TABLE, default_table_path

        d: dict = {"method": method, "grid": [self.theta_step, self.phi_step]}
        if method in ("slices", "ref2"):
            tables = [Path(self.placement_table) if self.placement_table else default_table_path(), PAPER_TABLE]
            d.update(interp=self.interp, algorithm=self.algorithm,
                     tables=[hashlib.sha256(t.read_bytes()).hexdigest()[:16] if t.is_file() else str(t)
                             for t in tables])
        elif method == "rbf":
            d["rbf"] = self.rbf
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


_ALLOWED = {
    "": {"name", "description", "materials", "budgets", "methods", "slices", "rbf", "evaluation", "render"},
    "materials": {"names", "kurt_library", "bsdf", "bsdf_dirs"},
    "budgets": {"table", "curve", "reference_n"},
    "methods": {"names"},
    "slices": {"table", "interp", "k", "p1", "p2"},
    "rbf": {"kernel", "shape", "transform"},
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
    try:
        raw = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise CompareConfigError(f"{path}: {e}") from None

    def bad(msg):
        raise CompareConfigError(f"{path}: {msg}")

    for sec, keys in _ALLOWED.items():
        d = raw if sec == "" else raw.get(sec, {})
        if not isinstance(d, dict):
            bad(f"[{sec}] must be a table")
        extra = set(d) - keys
        if extra:
            bad(f"unknown key{'s' if len(extra) > 1 else ''} {sorted(extra)} in [{sec or 'top level'}]; "
                f"allowed: {sorted(keys)}")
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
    table = tuple(int(k) for k in b.get("table", (14, 19)))
    curve = tuple(int(k) for k in b.get("curve", (1, 5, 8, 11, 14, 16, 19, 22)))
    for k in table + curve:
        if not 1 <= k <= N_SCHEMES:
            bad(f"[budgets]: scheme {k} does not exist (1..{N_SCHEMES})")
    counts = {h * (h + 1) // 2 for h in scheme_sizes()}
    ref_n = int(b.get("reference_n", 8911))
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
    r = dict(raw.get("rbf", {}))
    if r.get("kernel", RBF_KERNELS[0]) not in RBF_KERNELS:
        bad(f"[rbf] kernel = {r['kernel']!r}; allowed: {list(RBF_KERNELS)}")
    if r.get("transform", RBF_TRANSFORMS[0]) not in RBF_TRANSFORMS:
        bad(f"[rbf] transform = {r['transform']!r}; allowed: {list(RBF_TRANSFORMS)}")
    if "shape" in r and not float(r["shape"]) > 0:
        bad(f"[rbf] shape = {r['shape']} must be > 0")
    ev = raw.get("evaluation", {})
    from slicejax.grid import Grid

    try:
        Grid(float(ev.get("theta_step", 2.0)), float(ev.get("phi_step", 2.0)), 80.0)
    except ValueError as e:
        bad(f"[evaluation] {e}")
    rd = raw.get("render", {})
    stems = set(names) | {Path(f).stem for f in files}
    rmats = tuple(rd.get("materials", (names + [Path(f).stem for f in files])[:3]))
    for n in rmats:
        if n not in stems:
            bad(f"[render] materials: {n!r} is not one of the study's materials")
    rs = int(rd.get("scheme", table[0]))
    if rs not in set(curve) | set(table):
        bad(f"[render] scheme = {rs} must be one of the budgets' schemes")
    return CompareConfig(
        name=str(raw.get("name", p.stem)), materials=tuple(names), bsdf=tuple(files), table_schemes=table,
        curve_schemes=curve, reference_n=ref_n, methods=methods,
        placement_table=str(resolve_path(s["table"])) if s.get("table") else None, interp=interp,
        algorithm={"k": float(s.get("k", 0.9)), "p1": int(s.get("p1", 5)), "p2": int(s.get("p2", 5))},
        rbf=r, theta_step=float(ev.get("theta_step", 2.0)), phi_step=float(ev.get("phi_step", 2.0)),
        render_materials=rmats, render_scheme=rs, render_size=int(rd.get("size", 128)))


# --------------------------------------------------------------------------- cells


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _sources(cfg: CompareConfig):
    from slicejax.io.sources import resolve

    for n in cfg.materials:
        yield "simulated", resolve(material=n)
    for f in cfg.bsdf:
        yield "measured", resolve(bsdf=f)


def _slices_cell(cfg, src, n, hv, ref, grid):
    """(MRE, left out, placement dict) of adaptive slices, or None when n < n0."""
    from slicejax import pipeline
    from slicejax.io.tables import placement_for
    from slicejax.slices import Placement

    e_s, a_s, _ = placement_for(n, cfg.placement_table)
    pl = Placement(e_s=e_s, a_s=a_s, theta_max=80.0, min_step=0.5, hv=hv)
    st = pipeline.structure_for(pl)
    if n < st.n0:
        return None
    state = pipeline.simulate(src.brdf, n, pl, pipeline.AlgorithmParams(**cfg.algorithm))
    mre, left = pipeline.grid_mre(pl, state.measured, state.values, ref, grid, interp=cfg.interp)
    return mre, left, {"e_s": e_s, "a_s": a_s, "n0": st.n0, "exhausted": bool(state.exhausted)}


def _baseline_model(cfg, method, src, k):
    from slicejax.baselines import barycentric, rbf
    from slicejax.baselines.schemes import scheme
    from slicejax.brdf import evaluate

    sc = scheme(k)
    vals = evaluate(src.brdf, sc.pairs()).astype(np.float64)
    if method == "barycentric":
        return barycentric.fit(sc, vals)
    return rbf.fit(sc, vals, **cfg.rbf)


def run_compare(cfg: CompareConfig, out: Path, progress: bool = True) -> list[dict]:
    """Compute every (material, method, scheme) cell not already in ``out/cells.jsonl``."""
    from slicejax.baselines.schemes import scheme
    from slicejax.grid import Grid
    from slicejax.io.reference import reference_grid

    out.mkdir(parents=True, exist_ok=True)
    grid = Grid(cfg.theta_step, cfg.phi_step, 80.0)
    from slicejax.study.placement import git_commit

    fp = {m: cfg.fingerprint(m) for m in cfg.methods}
    commit = git_commit()  # the code computing this run's cells (each cell says which)
    path = out / "cells.jsonl"
    cells = []
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                c = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a kill: recomputed
            if c.get("config") == fp.get(c.get("method")):
                cells.append(c)
    done = {(c["material"], c["method"], c["scheme"]) for c in cells}
    renders = {}
    names = set()
    with open(path, "a") as fh:
        for kind, src in _sources(cfg):
            names.add(src.name)
            todo = [(m, k) for m in cfg.methods for k in cfg.schemes if (src.name, m, k) not in done]
            want_render = src.name in cfg.render_materials
            if not todo and not want_render:
                continue
            ref = reference_grid(src, grid, progress=progress)
            for method, k in todo:
                n = scheme(k).n
                t0 = time.perf_counter()
                extra = {}
                if method in ("slices", "ref2"):
                    r = _slices_cell(cfg, src, n, method == "slices", ref, grid)
                    if r is None:
                        mre, left = math.nan, 0
                        extra = {"note": "n < n0 of the placement"}
                    else:
                        mre, left, extra = r
                else:
                    mre, left = _baseline_model(cfg, method, src, k).grid_mre(ref, grid)
                cell = {"config": fp[method], "material": src.name, "kind": kind, "method": method, "scheme": k, "n": n,
                        "mre_percent": float(mre), "left_out": int(left), "seconds": time.perf_counter() - t0,
                        "commit": commit, **extra}
                fh.write(json.dumps(cell) + "\n")
                fh.flush()
                cells.append(cell)
                if progress:
                    _log(f"  {src.name}: {method} n={n}: MRE {mre:.3f} % ({cell['seconds']:.1f} s)")
            if want_render:
                renders[src.name] = _render(cfg, src)
            del ref
    # the journal may hold cells of materials, schemes or methods this config no longer has
    cells = [c for c in cells if c["material"] in names and c["scheme"] in cfg.schemes and c["method"] in cfg.methods]
    for name, (fig, scores) in renders.items():
        fig.savefig(out / f"fig10_{name}.png", dpi=fig.dpi)
        (out / f"fig10_{name}.json").write_text(json.dumps(scores, indent=1))
    return cells


def _render(cfg: CompareConfig, src):
    """Fig. 10 for one material: sphere renderings of the reference and each reconstruction
    at the render budget, 10x difference images, Delta E 2000 / PSNR."""
    from slicejax import pipeline
    from slicejax.baselines.schemes import scheme
    from slicejax.brdf import evaluate
    from slicejax.plotting import render_figure
    from slicejax.pointwise import point_geometry, reconstruct_at
    from slicejax.render import compare, render_batch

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
    cols, scores = [], {"material": src.name, "n": n, "scheme": cfg.render_scheme}
    refcmp = None
    for method in ("barycentric", "rbf", "slices"):
        if method not in cfg.methods:
            continue
        if method == "slices":
            from slicejax.io.tables import placement_for
            from slicejax.slices import Placement

            e_s, a_s, _ = placement_for(n, cfg.placement_table)
            pl = Placement(e_s=e_s, a_s=a_s, theta_max=80.0, min_step=0.5, hv=True)
            st = pipeline.structure_for(pl)
            if n < st.n0:
                continue
            state = pipeline.simulate(src.brdf, n, pl, pipeline.AlgorithmParams(**cfg.algorithm))

            def fn(d, st=st, state=state):
                return reconstruct_at(point_geometry(st, d), state.measured, state.values, cfg.interp)
        else:
            fn = _baseline_model(cfg, method, src, cfg.render_scheme)
        img = render_batch(clipped(fn), "sphere", size)
        c = compare(ref, img, scale=10.0)
        refcmp = c
        cols.append((LABELS[method], [np.asarray(c.test), np.asarray(c.difference)]))
        scores[method] = {"delta_e_mean": float(c.delta_e_mean), "psnr_db": float(c.psnr_db)}
    cols.insert(0, ("Reference", [np.asarray(refcmp.reference), np.zeros_like(np.asarray(refcmp.reference))]))
    cap = "   ".join(f"{LABELS[m]}: dE {v['delta_e_mean']:.2f} / {v['psnr_db']:.1f} dB"
                     for m, v in scores.items() if isinstance(v, dict))
    fig = render_figure(cols, caption=cap, row_labels=["sphere", "|diff| x10"],
                        title=f"{src.name}: {n} samples (point lights)")
    return fig, scores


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


def _n_of(k: int) -> int:
    from slicejax.baselines.schemes import scheme_sizes

    h = scheme_sizes()[k - 1]
    return h * (h + 1) // 2


def write_outputs(cfg: CompareConfig, cells: list[dict], out: Path, command: str) -> dict:
    """results.csv, table2.md/.csv, fig8.png, fig9.png, summary.json."""
    cols = ["material", "kind", "method", "scheme", "n", "mre_percent", "left_out", "seconds", "e_s", "a_s", "n0",
            "commit"]
    commits = sorted({c.get("commit", "unknown") for c in cells})
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, cols, extrasaction="ignore")
        w.writeheader()
        for c in sorted(cells, key=lambda c: (c["material"], c["method"], c["n"])):
            w.writerow(c)
    mats = sorted({c["material"] for c in cells}, key=lambda m: ({c["material"]: c["kind"] for c in cells}[m], m))
    mre = {(c["material"], c["method"], c["scheme"]): c["mre_percent"] for c in cells}
    order = [m for m in ("barycentric", "rbf", "ref2", "slices") if m in cfg.methods]
    md = ["| samples | material | " + " | ".join(LABELS[m] for m in order) + " |",
          "|---|---|" + "---|" * len(order)]
    with open(out / "table2.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["n", "material"] + order)
        for k in cfg.table_schemes:
            for m in mats:
                v = [mre.get((m, meth, k), math.nan) for meth in order]
                w.writerow([_n_of(k), m] + [f"{x:.4g}" for x in v])
                md.append(f"| {_n_of(k):,} | {m} | " + " | ".join(f"{x:.2f}%" for x in v) + " |")
    (out / "table2.md").write_text(
        f"# Table 2: MRE of the compared methods (study `{cfg.name}`)\n\n" + "\n".join(md) + "\n\n"
        f"Grid: theta step {cfg.theta_step:g} deg, phi step {cfg.phi_step:g} deg, theta <= 80 deg.\n"
        f"Slices and Ref. [2]: interpolation along slices `{cfg.interp}`.\n"
        f"Command: `{command}` at commit `{', '.join(commits)}` (each cell's commit: `results.csv`).\n")

    # Figs. 8 and 9, drawn by slicejax.plotting
    from slicejax.study import figures

    curve_n = sorted({_n_of(k) for k in cfg.schemes})
    figures.fig8(cells, mats, order, LABELS, curve_n).savefig(out / "fig8.png")
    figures.fig9(cells, mats, order, LABELS, [_n_of(k) for k in cfg.table_schemes]).savefig(out / "fig9.png")

    summary = {"study": cfg.name, "command": command, "commit": ", ".join(commits),
               "slicejax_version": slicejax.__version__, "config": asdict(cfg), **summarize(cfg, cells)}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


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
    cells = run_compare(cfg, out, progress=not getattr(args, "quiet", False))
    summary = write_outputs(cfg, cells, out, command)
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
