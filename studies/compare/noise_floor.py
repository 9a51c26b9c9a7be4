"""How the value transform's offset copes with a device's noise floor: adaptive acquisition
at n = 8911 (placement 16 / 36) on readings with additive Gaussian noise of sigma = FLOOR x
the channel's peak (clipped at 0), reconstructed with PCHIP and scored on the full grid
against the noise-free reference, for the untransformed method and log offsets REL of 1e-6,
1e-4 and 1e-3. Why the default REL is not the smallest: `noise_floor.txt`.

    .venv/bin/python studies/compare/noise_floor.py [MATERIAL ...] > studies/compare/noise_floor.txt
"""
import sys

import jax.numpy as jnp
import numpy as np

from slicejax import pipeline, sampling
from slicejax.brdf import evaluate
from slicejax.grid import FULL_GRID
from slicejax.io.reference import prepared_reference
from slicejax.io.sources import resolve
from slicejax.slices import Placement
from slicejax.study.framework import git_commit
from slicejax.transform import TransformSpec

mats = sys.argv[1:] or ["kurt-purple-satin", "kurt-wood", "kurt-brushed-aluminium"]
pl, n = Placement(16.0, 36.0), 8911
st = pipeline.structure_for(pl)
rels = (None, 1e-6, 1e-4, 1e-3)
print(f"# full-grid MRE % (PCHIP), n = {n}, e_s = 16, a_s = 36; noise sigma = floor x channel peak")
print(f"# commit {git_commit()}")
print("material | floor | " + " | ".join("none" if r is None else f"log {r:g}" for r in rels))
for name in mats:
    src = resolve(name)
    ref = prepared_reference(src, pl, FULL_GRID, progress=False)
    clean = np.asarray(evaluate(src.brdf, st.dirs), np.float32)
    peak = clean.max(axis=0)
    for floor in (0.0, 1e-5, 1e-4):
        rng = np.random.default_rng(0)
        noisy = np.maximum(clean + floor * peak * rng.standard_normal(clean.shape).astype(np.float32), 0)
        row = []
        for rel in rels:
            spec = TransformSpec("log", rel) if rel else TransformSpec()
            s = sampling.run_jit(pipeline.sampler_for(pl, n, transform=spec), jnp.asarray(noisy))
            tf = pipeline.value_transform(spec, s)
            mre, _ = pipeline.grid_mre(pl, s.measured, s.values, ref, FULL_GRID, "pchip", tf)
            row.append(f"{mre:.2f}")
        print(f"{name} | {floor:g} | " + " | ".join(row), flush=True)
