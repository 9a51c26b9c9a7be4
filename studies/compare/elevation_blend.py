"""A lever for the between-subspace error that lost: blending the four subspaces of an
elevation cell (theta_i, theta_v brackets) with the triangulation along the cell's diagonal
(the direction theta_v - theta_i = const that a specular lobe follows) instead of bilinearly.
MRE on 100,000 seeded random grid nodes, n = 8911, placement 16 / 36, PCHIP, for the
untransformed method and log offsets 1e-6 and 1e-4. The reconstruction's other terms (the
horizontal / vertical slices, h + v - 3c) are left as they are.

    .venv/bin/python studies/compare/elevation_blend.py [MATERIAL ...] > studies/compare/elevation_blend.txt
"""
import dataclasses
import sys

import jax.numpy as jnp
import numpy as np

from slicejax import pipeline
from slicejax.brdf import evaluate
from slicejax.grid import FULL_GRID, subset_points
from slicejax.io.sources import resolve
from slicejax.reconstruct.lattice import brackets
from slicejax.reconstruct.pointwise import point_geometry, reconstruct_at_jit
from slicejax.slices import Placement
from slicejax.study.framework import git_commit
from slicejax.transform import TransformSpec, ValueTransform


def diagonal_weights(z, w):
    """Barycentric weights of the subspaces (00, 01, 10, 11) in the triangle of (z, w)."""
    up = z >= w
    return np.stack([np.where(up, 1 - z, 1 - w), np.where(up, 0.0, w - z), np.where(up, z - w, 0.0),
                     np.where(up, w, z)])


mats = sys.argv[1:] or ["kurt-brushed-aluminium", "kurt-purple-satin", "kurt-wood"]
dirs = subset_points(FULL_GRID, 100_000, 7)
pl, n = Placement(16.0, 36.0), 8911
st = pipeline.structure_for(pl)
pg = point_geometry(st, dirs)
_, z = brackets(dirs[:, 0], st.elev)
_, w = brackets(dirs[:, 2], st.elev)
pg_diag = dataclasses.replace(pg, w_sub=jnp.asarray(diagonal_weights(z, w), pg.w_sub.dtype))
print(f"# MRE % on 100,000 seeded grid nodes, n = {n}, e_s = 16, a_s = 36, PCHIP; commit {git_commit()}")
print("material | transform | bilinear (as built) | diagonal triangulation")
for name in mats:
    src = resolve(name)
    ref = np.asarray(evaluate(src.brdf, dirs), np.float64)
    ok = ref > 0
    for rel in (None, 1e-6, 1e-4):
        spec = TransformSpec("log", rel) if rel else TransformSpec()
        s = pipeline.simulate(src.brdf, n, pl, transform=spec)
        tf = None if rel is None else ValueTransform(s.offset, "log")
        out = []
        for g in (pg, pg_diag):
            r = np.asarray(reconstruct_at_jit(g, s.measured, s.values, "pchip", tf), np.float64)
            out.append(100 * np.mean(np.abs(ref - r)[ok] / ref[ok]))
        print(f"{name} | {'none' if rel is None else f'log {rel:g}'} | {out[0]:.3f} | {out[1]:.3f}", flush=True)
