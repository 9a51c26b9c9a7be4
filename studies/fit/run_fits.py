"""Fit study (issue 6, item 4): Kurt and Ward-family fits of the real measured RGL files and
of their adaptive acquisitions at n = 8911, scored like the other methods: MRE against the
measured BRDF on seeded random nodes of the paper's evaluation grid (θ ≤ 80° in 2° steps,
φ in 2° steps), with its standard error.

    .venv/bin/python studies/fit/run_fits.py [--files all|a,b,...] [--recon a,b,...] [--out DIR]
        [--holdout N] [--mcmc FILE] [--steps N]

Resumable: every finished fit is journaled to DIR/rows.jsonl with its command and commit, and
a rerun at the same (clean) commit reuses it.

Every fit is `slicejax fit --model M (--bsdf FILE | RUN.h5 | BRDF.h5) --points 4096 ...`
run in-process (one compile per model configuration). For the `--recon` files the study
also runs `slicejax simulate --bsdf FILE --n 8911 --out RUN.h5` (adaptive slices, the
placement table's e_s/a_s) and `slicejax reconstruct RUN.h5 --out BRDF.h5` (full grid),
fits both the table and the reconstruction, and scores the fits and the reconstruction
itself on the same grid nodes. Tables go to `studies/fit/results.md` and `results.csv`,
FIT/RUN/BRDF files to --out.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
RGL = ROOT.parent / "shared" / "data" / "rgl_isotropic_rgb"

CONFIGS = [
    ("ward", ["--model", "ward"]),
    ("ward-duer", ["--model", "ward-duer"]),
    ("ward-gmd", ["--model", "ward-gmd"]),
    ("kurt L=1", ["--model", "kurt", "--lobes", "1"]),
    ("kurt L=2", ["--model", "kurt", "--lobes", "2"]),
]


def _run(argv: list[str]) -> dict:
    from slicejax.cli import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(argv)
    if rc != 0:
        raise RuntimeError(f"slicejax {' '.join(argv)} exited {rc}")
    return json.loads(buf.getvalue())


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--files", default="all", help="comma-separated file stems, or 'all' (every RGL file)")
    ap.add_argument("--out", default="/tmp/slicejax-fit-study")
    ap.add_argument("--holdout", type=int, default=20000)
    ap.add_argument("--mcmc", default="paper_blue", help="file whose Ward fit also gets a posterior ('' for none)")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--recon", default="paper_blue,satin_purple,vch_dragon_eye_red",
                    help="files also acquired adaptively at n = 8911 and reconstructed ('' for none)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "slicejax"], cwd=ROOT, capture_output=True,
                                text=True).stdout.strip())
    # rows already computed at this commit (out/rows.jsonl) are reused: the study resumes
    journal = out / "rows.jsonl"
    done = {}
    if journal.is_file():
        for line in journal.read_text().splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                r = json.loads(line)
                if r.get("commit") == commit and not dirty:
                    done[r["command"]] = r

    def once(cmd, compute):
        """The row of ``cmd``: from the journal, else ``compute()`` (timed, journaled)."""
        if cmd in done:
            return done[cmd]
        t = time.perf_counter()
        row = {**compute(), "seconds": time.perf_counter() - t, "command": cmd, "commit": commit}
        with open(journal, "a") as fh:
            fh.write(json.dumps(row) + "\n")
        print(json.dumps(row), file=sys.stderr, flush=True)
        return row

    rows = []
    files = args.files.split(",") if args.files != "all" else sorted(p.name[:-9] for p in RGL.glob("*_rgb.bsdf"))
    for name in files:
        bsdf = RGL / f"{name}_rgb.bsdf"
        for label, margs in CONFIGS:
            fit_path = out / f"{name}.{label.replace(' ', '').replace('=', '')}.h5"
            argv = ["fit", *margs, "--bsdf", str(bsdf), "--points", "4096", "--holdout", str(args.holdout),
                    "--seed", "0", "--out", str(fit_path), "--json"]
            def compute(argv=argv, name=name, label=label):
                o = _run(argv)
                return {"file": name, "model": label, "mre_fit_percent": o["mre_percent"],
                        "mre_grid_percent": o["mre_holdout_percent"], "mre_grid_stderr": o["mre_holdout_stderr"],
                        "rms_log": o["rms"], "iterations": o["iterations"], "converged": o["converged"]}

            rows.append(once("slicejax " + " ".join(argv), compute))
        _write(rows, [], None, commit, dirty, args)  # partial tables while the study runs
    recon_rows = [r for name in filter(None, args.recon.split(",")) for r in _recon(name, out, args.holdout, once)]
    post = None
    if args.mcmc:
        bsdf = RGL / f"{args.mcmc}_rgb.bsdf"
        fit_path = out / f"{args.mcmc}.ward.mcmc.h5"
        argv = ["fit", "--model", "ward", "--bsdf", str(bsdf), "--points", "4096", "--holdout", str(args.holdout),
                "--seed", "0", "--mcmc", "--steps", str(args.steps), "--out", str(fit_path), "--json"]
        t = time.perf_counter()
        o = _run(argv)
        post = {"file": args.mcmc, "command": "slicejax " + " ".join(argv), "seconds": time.perf_counter() - t,
                "stderr": o["stderr"], "params": o["params"], **o["posterior"]}
        (HERE / f"posterior_{args.mcmc}_ward.json").write_text(json.dumps(post, indent=1))
        import shutil

        shutil.copy(o["corner"], HERE / f"corner_{args.mcmc}_ward.png")
    _write(rows, recon_rows, post, commit, dirty, args)
    return 0


def _holdout_nodes(n: int, seed: int = 1):
    """The grid nodes `slicejax fit --holdout n --seed 0` scores on (seed + 1)."""
    from slicejax.fit._points import grid_directions, grid_points
    from slicejax.grid import FULL_GRID

    idx = grid_points(FULL_GRID, n, seed=seed, specular_fraction=0.0)
    return idx, grid_directions(FULL_GRID, idx)


def _mre(ref, rec):
    import numpy as np

    pos = ref > 0
    per_pair = np.where(pos, np.abs(rec - ref) / np.where(pos, ref, 1.0), 0.0).sum(1) / np.maximum(pos.sum(1), 1)
    per_pair = per_pair[pos.any(1)]
    return 100.0 * float(np.mean(np.abs(rec[pos] - ref[pos]) / ref[pos])), \
        100.0 * float(per_pair.std(ddof=1) / np.sqrt(len(per_pair)))


def _recon(name: str, out: Path, holdout: int, once) -> list[dict]:
    """Adaptive acquisition at n = 8911, reconstruction, and fits of both; scored against
    the measured file on the held-out grid nodes. ``once(cmd, compute)``: the journal."""
    import numpy as np

    from slicejax.brdf import evaluate
    from slicejax.io import fit_file as fio
    from slicejax.io.bsdf import load_bsdf

    bsdf = RGL / f"{name}_rgb.bsdf"
    run, dense = out / f"{name}.n8911.run.h5", out / f"{name}.n8911.brdf.h5"
    idx, dirs = _holdout_nodes(holdout)
    ref = evaluate(load_bsdf(bsdf), dirs).astype(np.float64)

    def acquire():
        sim = _run(["simulate", "--bsdf", str(bsdf), "--n", "8911", "--no-mre", "--out", str(run), "--json"])
        rec = _run(["reconstruct", str(run), "--out", str(dense), "--json"])
        mre, se = _mre(ref, fio.read_grid_points(dense, idx))
        return {"file": name, "model": "reconstruction (slices, linear)", "fitted_to": f"RUN n={sim['n']}",
                "mre_grid_percent": mre, "mre_grid_stderr": se, "mre_fit_percent": None, "converged": None,
                "placement": f"e_s={sim['e_s']:g}, a_s={sim['a_s']:g}", "reconstruct_seconds": rec["seconds"]}

    rows = [once(f"slicejax simulate --bsdf {bsdf} --n 8911 --out {run}; slicejax reconstruct {run} --out {dense}",
                 acquire)]
    for label, margs in CONFIGS:
        for kind, src in (("RUN", run), ("BRDF", dense)):
            fit_path = out / f"{name}.n8911.{kind}.{label.replace(' ', '').replace('=', '')}.h5"
            argv = ["fit", *margs, str(src), "--points", "4096", "--holdout", "0", "--seed", "0",
                    "--out", str(fit_path), "--json"]

            def compute(argv=argv, fit_path=fit_path, label=label, kind=kind):
                o = _run(argv)
                mre, se = _mre(ref, evaluate(fio.load_fit(fit_path), dirs).astype(np.float64))
                return {"file": name, "model": label, "fitted_to": f"{kind} n=8911", "mre_grid_percent": mre,
                        "mre_grid_stderr": se, "mre_fit_percent": o["mre_percent"], "converged": o["converged"]}

            rows.append(once("slicejax " + " ".join(argv), compute))
    return rows


def _write(rows, recon_rows, post, commit, dirty, args):
    with open(HERE / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    files = list(dict.fromkeys(r["file"] for r in rows))
    labels = [c[0] for c in CONFIGS]
    by = {(r["file"], r["model"]): r for r in rows}
    lines = [
        "# Fit study: Kurt and Ward fits of the measured RGL files",
        "",
        f"Produced by `.venv/bin/python studies/fit/run_fits.py --files {args.files} --holdout {args.holdout}` "
        f"at commit `{commit}`" + (" (with uncommitted changes in slicejax/)" if dirty else "") + ".",
        "",
        "Each fit: `slicejax fit --model M --bsdf FILE --points 4096 --holdout "
        f"{args.holdout} --seed 0` (4096 seeded direction pairs, 3/4 uniform over θ ≤ 80°, 1/4 near "
        "the mirror direction; weighted log residuals; Levenberg–Marquardt from 8 seeded starts; "
        "per-channel parameters; γ fixed at 0, the files being isotropic).",
        "",
        f"**Grid MRE** (percent): mean relative error against the measured BRDF on {args.holdout} seeded random "
        "nodes of the paper's evaluation grid (θ ∈ {0, 2, …, 80}°, φ ∈ {0, 2, …, 358}°, three channels; "
        "docs/decisions.md, section 5), ± its standard error over direction pairs.",
        "",
        "| file | " + " | ".join(labels) + " |",
        "|---|" + "---|" * len(labels),
    ]
    for fl in files:
        cells = []
        for lb in labels:
            r = by.get((fl, lb))
            cells.append("–" if r is None else f"{r['mre_grid_percent']:.1f} ± {r['mre_grid_stderr']:.1f}"
                         + ("" if r["converged"] else " (nc)"))
        lines.append(f"| {fl} | " + " | ".join(cells) + " |")
    lines += ["", "MRE on the fitted points themselves (percent), LM iterations and wall time (2 shared CPU cores):",
              "", "| file | model | MRE fitted | rms log residual | iterations | converged | seconds |",
              "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['file']} | {r['model']} | {r['mre_fit_percent']:.2f} | {r['rms_log']:.4f} | "
                     f"{r['iterations']} | {r['converged']} | {r['seconds']:.0f} |")
    if recon_rows:
        with open(HERE / "results_n8911.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(recon_rows[0]))
            w.writeheader()
            w.writerows(recon_rows)
        rfiles = list(dict.fromkeys(r["file"] for r in recon_rows))
        rby = {(r["file"], r["model"], r["fitted_to"].split()[0]): r for r in recon_rows}
        direct = {(r["file"], r["model"]): r for r in rows}
        lines += ["", "## Fits of the adaptive acquisition at n = 8911", "",
                  "`slicejax simulate --bsdf FILE --n 8911` (adaptive slices, e_s/a_s from the placement table), "
                  "`slicejax reconstruct` (full grid, linear), then `slicejax fit` to the measurement table "
                  "(RUN: 4096 of its 8911 samples, seeded) and to the reconstruction (BRDF: 4096 grid nodes). "
                  f"Every entry: grid MRE (percent) against the measured file on the same {args.holdout} nodes "
                  "as above, ± standard error; 'direct' repeats the fit of the measured file.", "",
                  "| file | model | direct | RUN n=8911 | BRDF n=8911 |", "|---|---|---|---|---|"]

        def cell(r):
            return "–" if r is None else f"{r['mre_grid_percent']:.1f} ± {r['mre_grid_stderr']:.1f}"

        for fl in rfiles:
            r = rby[(fl, "reconstruction (slices, linear)", "RUN")]
            lines.append(f"| {fl} | **reconstruction itself** | – | – | {cell(r)} |")
            for lb in labels:
                lines.append(f"| {fl} | {lb} | {cell(direct.get((fl, lb)))} | {cell(rby.get((fl, lb, 'RUN')))} | "
                             f"{cell(rby.get((fl, lb, 'BRDF')))} |")
    if post is not None:
        lines += ["", f"## Posterior (emcee) of the Ward fit of {post['file']}", "",
                  f"`{post['command']}` ({post['nwalkers']} walkers, {post['nsteps']} steps, first {post['burn']} "
                  f"discarded, acceptance {post['acceptance']:.2f}, {post['seconds']:.0f} s). "
                  "Noise model: weighted log "
                  "residuals iid N(0, σ²), σ marginalised (Jeffreys); flat priors within the parameter bounds.",
                  "", "| parameter | LM value | median | 68 % interval | half width | linearised stderr | τ (steps) |",
                  "|---|---|---|---|---|---|---|"]
        for n, s in post["summary"].items():
            lm = _lm_value(post["params"], n)
            se = post["stderr"].get(n)
            tau = post["autocorr_steps"].get(n)
            lines.append(f"| {n} | {lm:.5g} | {s['median']:.5g} | [{s['lo']:.5g}, {s['hi']:.5g}] | "
                         f"{s['half_width']:.3g} | {se if se is None else f'{se:.3g}'} | "
                         f"{tau if tau is None else f'{tau:.0f}'} |")
        lines += ["", f"Corner plot: `corner_{post['file']}_ward.png`. The posterior is conditional on the model: "
                  "model error dominates these residuals and is correlated between neighbouring samples, so "
                  "the widths are a lower bound on the real uncertainty."]
    (HERE / "results.md").write_text("\n".join(lines) + "\n")


def _lm_value(params, name):
    key, _, chan = name.partition(".")
    v = params[key]
    return v["rgb".index(chan)] if chan else v[0]


if __name__ == "__main__":
    raise SystemExit(main())
