"""A per-material choice of the reconstruction's value domain, made from the first batch
(a lever measured, not adopted): the sampler decides in log(f + d); the reconstruction is
then done in the log domain or in the values themselves, whichever predicts the slice
intersections better when each interior elevation's intersections are left out and
predicted from the two neighbouring elevations (linear blend in that domain, mean relative
error). Scored on the tuning grid (4 / 6 deg) of the comparison study at n = 8911, with the
placement of the study's table and PCHIP.

    .venv/bin/python studies/compare/auto_domain.py > studies/compare/auto_domain.txt
"""
import numpy as np

from slicejax import pipeline
from slicejax.grid import Grid
from slicejax.io.reference import reference_grid
from slicejax.io.tables import placement_for
from slicejax.slices import Placement
from slicejax.study import compare
from slicejax.study.framework import git_commit
from slicejax.transform import TransformSpec, ValueTransform


def elevation_loo(st, values, d) -> tuple[float, float]:
    """Mean relative error of predicting every interior elevation's intersections from its
    two neighbours (along theta_i and along theta_v), in the values and in log(f + d)."""
    v = np.asarray(values, np.float64)[st.corner_u]  # (E, E, C, 3)
    e = np.asarray(st.elev, np.float64)
    t = ((e[1:-1] - e[:-2]) / (e[2:] - e[:-2]))[:, None, None, None]
    out = []
    for f, g in ((lambda x: x, lambda x: x), (lambda x: np.log(np.maximum(x, 0) + d), lambda x: np.exp(x) - d)):
        err = []
        for axis in (0, 1):
            vv = np.moveaxis(v, axis, 0)
            pred, ref = g((1 - t) * f(vv[:-2]) + t * f(vv[2:])), vv[1:-1]
            ok = ref > 0
            err.append(np.abs(pred - ref)[ok] / ref[ok])
        out.append(float(np.mean(np.concatenate(err))))
    return out[0], out[1]


cfg = compare.load_config(compare.DEFAULT_CONFIG)
grid, n, spec = Grid(4.0, 6.0, 80.0), 8911, TransformSpec("log", 1e-4)
e_s, a_s, _ = placement_for(n, None)
pl = Placement(e_s, a_s)
st = pipeline.structure_for(pl)
print(f"# MRE % on the 4 / 6 deg grid, n = {n}, e_s = {e_s:g}, a_s = {a_s:g}, PCHIP, decisions in log "
      f"(rel {spec.rel:g}); commit {git_commit()}")
print("material | kind | log reconstruction | values reconstruction | elevation-LOO values / log | auto")
rows = []
for kind, src in compare._sources(cfg):
    ref = reference_grid(src, grid, progress=False)
    s = pipeline.simulate(src.brdf, n, pl, transform=spec)
    m_log, _ = pipeline.grid_mre(pl, s.measured, s.values, ref, grid, "pchip", ValueTransform(s.offset, "log"))
    m_none, _ = pipeline.grid_mre(pl, s.measured, s.values, ref, grid, "pchip", None)
    lv, ll = elevation_loo(st, np.asarray(s.values), np.asarray(s.offset, np.float64))
    auto = m_log if ll < lv else m_none
    rows.append((kind, m_log, m_none, auto))
    print(f"{src.name} | {kind} | {m_log:.3f} | {m_none:.3f} | {lv:.3f} / {ll:.3f} | {auto:.3f}", flush=True)
for kind in ("simulated", "measured"):
    r = np.array([x[1:] for x in rows if x[0] == kind])
    gm = np.exp(np.log(r).mean(axis=0))
    print(f"# {kind}: geometric mean MRE log {gm[0]:.3f}, values {gm[1]:.3f}, auto {gm[2]:.3f}")
