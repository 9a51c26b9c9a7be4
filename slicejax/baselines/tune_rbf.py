"""Choose the RBF kernel and shape by measurement on the simulated Kurt materials.

``python -m slicejax.baselines.tune_rbf [--schemes 8,14,19] [--theta-step 4 --phi-step 6]``

For every Kurt library material (analytic, simulated; the measured RGL files are the held-out
test set and are never used here), every scheme, kernel and shape it fits the RBF interpolant
and computes the MRE on a reduced grid. Candidates are scored like the paper's Eq. (3): the
mean over (material, scheme) of MRE / (best MRE of any candidate for that material and
scheme), so each case counts equally whatever its absolute error. Prints a table, the
winner, and (``--json``) everything.

Results and the choice made from them: ``slicejax.baselines.rbf`` module docstring.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from slicejax.baselines import _separable, barycentric, rbf
from slicejax.baselines.schemes import scheme
from slicejax.brdf import evaluate
from slicejax.grid import Grid
from slicejax.io.materials import library
from slicejax.io.reference import reference_grid
from slicejax.io.sources import resolve
from slicejax.metrics import mre_terms_np

SHAPES = (0.1, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0)  # the rbf.py table includes 0.1 and 0.3 (the default)


def _mres(model, refs: np.ndarray, grid: Grid) -> np.ndarray:
    """MRE (percent) per material of a model fitted to all materials' channels at once."""
    M = refs.shape[0]
    K = model._map(_separable.grid_directions(grid))
    tot = np.zeros(M)
    cnt = np.zeros(M)
    for gv, s in _separable.slabs(K, model.C, grid, model.beta, np.float64, model._post()):
        s = s.reshape(s.shape[:3] + (M, 3))
        for m in range(M):
            a, b, _ = mre_terms_np(refs[m][:, gv], s[..., m, :])
            tot[m] += a
            cnt[m] += b
    return 100.0 * tot / np.maximum(cnt, 1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m slicejax.baselines.tune_rbf", description=__doc__.split("\n")[0])
    ap.add_argument("--schemes", default="8,14,19")
    ap.add_argument("--kernels", default=",".join(rbf.KERNELS))
    ap.add_argument("--shapes", default=",".join(f"{s:g}" for s in SHAPES))
    ap.add_argument("--transforms", default=",".join(rbf.TRANSFORMS))
    ap.add_argument("--theta-step", type=float, default=4.0)
    ap.add_argument("--phi-step", type=float, default=6.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    schemes = [int(k) for k in args.schemes.split(",")]
    cands = [(t, k, float(s)) for t in args.transforms.split(",") for k in args.kernels.split(",")
             for s in args.shapes.split(",")]
    grid = Grid(args.theta_step, args.phi_step, 80.0)
    mats = [n for n in library() if n.startswith("kurt-")]
    srcs = [resolve(material=n) for n in mats]
    refs = np.stack([reference_grid(src, grid, progress=False) for src in srcs])
    mre = np.full((len(mats), len(schemes), len(cands)), np.nan)
    bary = np.full((len(mats), len(schemes)), np.nan)
    t0 = time.perf_counter()
    for js, k in enumerate(schemes):
        sc = scheme(k)
        vals = np.concatenate([evaluate(src.brdf, sc.pairs()).astype(np.float64) for src in srcs], axis=1)
        bary[:, js] = _mres(_BaryAsCore(barycentric.fit(sc, vals)), refs, grid)
        for jc, (tr, kern, shape) in enumerate(cands):
            try:
                m = rbf.fit(sc, vals, kern, shape, transform=tr)
            except ValueError:
                continue  # too ill-conditioned: the candidate is out for this case
            mre[:, js, jc] = _mres(m, refs, grid)
        print(f"  scheme {k}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    best = np.nanmin(mre, axis=2, keepdims=True)
    score = np.nanmean(mre / best, axis=(0, 1))
    score[np.isnan(mre).any(axis=(0, 1))] = np.inf  # failing anywhere disqualifies
    win = int(np.argmin(score))
    rows = [{"transform": t, "kernel": k, "shape": s, "score": float(score[j]),
             "mean_mre_percent": {str(sc): float(np.nanmean(mre[:, i, j])) for i, sc in enumerate(schemes)}}
            for j, (t, k, s) in enumerate(cands)]
    bary_row = {str(sc): float(bary[:, i].mean()) for i, sc in enumerate(schemes)}
    if args.json:
        print(json.dumps({"grid": grid.to_dict(), "schemes": schemes, "materials": mats, "candidates": rows,
                          "best": dict(zip(("transform", "kernel", "shape"), cands[win])),
                          "barycentric_mean_mre_percent": bary_row,
                          "mre_percent": mre.tolist(), "barycentric_mre_percent": bary.tolist()}))
    else:
        print(f"{'transform':9s} {'kernel':9s} {'shape':>5s} {'score':>7s}  "
              + "  ".join(f"MRE@{k:>3d}" for k in schemes))
        for r in rows:
            print(f"{r['transform']:9s} {r['kernel']:9s} {r['shape']:5g} {r['score']:7.3f}  "
                  + "  ".join(f"{v:7.3f}" for v in r["mean_mre_percent"].values()))
        print(f"{'barycentric':25s} {'':7s}  " + "  ".join(f"{v:7.3f}" for v in bary_row.values()))
        print("best: transform {}, kernel {}, shape {:g}".format(*cands[win]))
    return 0


class _BaryAsCore:
    """A barycentric interpolant seen through the RBF interface ``_mres`` uses."""

    def __init__(self, b):
        self._b, self.C, self.beta = b, b.F, None

    def _map(self, dirs):
        return barycentric.weight_matrix(self._b.triangulation, dirs)

    def _post(self):
        return None


if __name__ == "__main__":
    raise SystemExit(main())
