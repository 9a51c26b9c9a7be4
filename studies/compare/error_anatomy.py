"""Where the adaptive slices' error comes from on a narrow-lobed material (issue 4 report):
MRE split by the reference value (relative to its maximum) and by the half-vector angle, for
linear and PCHIP interpolation along slices without a value transform and for the default
method (PCHIP, log transform), on 200,000 seeded random nodes of the evaluation grid.

    .venv/bin/python studies/compare/error_anatomy.py [MATERIAL] [N]     # default kurt-brushed-aluminium 8911
"""
import sys

import numpy as np

from slicejax import pipeline
from slicejax.brdf import evaluate
from slicejax.defaults import DEFAULT_INTERP, DEFAULT_TRANSFORM, DEFAULT_TRANSFORM_REL
from slicejax.io.sources import resolve
from slicejax.io.tables import PAPER_TABLE, placement_for
from slicejax.reconstruct.pointwise import point_geometry, reconstruct_at_jit
from slicejax.slices import Placement
from slicejax.transform import TransformSpec

name = sys.argv[1] if len(sys.argv) > 1 else "kurt-brushed-aluminium"
src = resolve(material=name)
n = int(sys.argv[2]) if len(sys.argv) > 2 else 8911
print(f"{name}, n = {n}")
e_s, a_s, _ = placement_for(n, PAPER_TABLE)
print(f"placement (paper's Table 1): e_s = {e_s:g}, a_s = {a_s:g}")
pl = Placement(e_s, a_s)
st = pipeline.structure_for(pl)
spec = TransformSpec(DEFAULT_TRANSFORM, DEFAULT_TRANSFORM_REL)
states = {"none": pipeline.simulate(src.brdf, n, pl), "default": pipeline.simulate(src.brdf, n, pl, transform=spec)}
rng = np.random.default_rng(0)
N = 200_000
ti, tv = rng.integers(0, 41, N), rng.integers(0, 41, N)  # the grid: theta in 2 deg steps to 80
pi, pv = rng.integers(0, 180, N), rng.integers(0, 180, N)  # phi in 2 deg steps
d = np.stack([ti * 2.0, pi * 2.0, tv * 2.0, pv * 2.0], 1)
ref = np.asarray(evaluate(src.brdf, d), np.float64)
rel = {}
pg = point_geometry(st, d)
for key, (interp, which) in {"linear": ("linear", "none"), "pchip": ("pchip", "none"),
                             "default": (DEFAULT_INTERP, "default")}.items():
    s = states[which]
    tf = pipeline.value_transform(spec, s) if which == "default" else None
    r = np.asarray(reconstruct_at_jit(pg, s.measured, s.values, interp, tf), np.float64)
    rel[key] = np.abs(r - ref) / ref
    print(f"{key} ({interp}, transform {spec.kind + f' {spec.rel:g}' if tf is not None else 'none'}): "
          f"MRE {100 * rel[key].mean():.1f} %")


def share(m, interp):
    """This subset's contribution to the MRE (percentage points)."""
    return 100 * rel[interp][m].sum() / rel[interp].size


print("\nby reference value / its maximum:")
q = ref / ref.max()
for lo, hi in [(0, 1e-4), (1e-4, 1e-3), (1e-3, 1e-2), (1e-2, 1e-1), (1e-1, 1.01)]:
    m = (q >= lo) & (q < hi)
    print(f"  [{lo:g}, {hi:g}): {100 * m.mean():5.1f} % of values, contributes {share(m, 'linear'):6.1f} (linear) / "
          f"{share(m, 'pchip'):6.1f} (pchip) / {share(m, 'default'):6.1f} (default) MRE points, median relative "
          f"error {np.median(rel['linear'][m]) if m.any() else 0:.3f} / "
          f"{np.median(rel['default'][m]) if m.any() else 0:.3f}")

print("\nby the half-vector's angle from the normal:")
t_i, p_i, t_v, p_v = np.radians(d.T)
wi = np.stack([np.sin(t_i) * np.cos(p_i), np.sin(t_i) * np.sin(p_i), np.cos(t_i)], 1)
wv = np.stack([np.sin(t_v) * np.cos(p_v), np.sin(t_v) * np.sin(p_v), np.cos(t_v)], 1)
h = wi + wv
h /= np.linalg.norm(h, axis=1, keepdims=True)
th = np.degrees(np.arccos(np.clip(h[:, 2], -1, 1)))
for lo, hi in [(0, 5), (5, 15), (15, 30), (30, 90)]:
    m = (th >= lo) & (th < hi)
    print(f"  [{lo}, {hi}) deg: {100 * m.mean():5.1f} % of points, MRE there {100 * rel['linear'][m].mean():6.1f} % "
          f"(linear) / {100 * rel['pchip'][m].mean():6.1f} % (pchip) / {100 * rel['default'][m].mean():6.1f} % "
          f"(default), {share(m, 'linear'):5.1f} / {share(m, 'pchip'):5.1f} / {share(m, 'default'):5.1f} MRE points")
