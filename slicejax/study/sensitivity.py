"""``python -m slicejax.study sensitivity --out FIG``: which material properties make a
material hard to acquire: the elasticity of the reconstruction's MRE with respect to each
model parameter (:mod:`slicejax.sensitivity`) over the library's materials of one family."""

from __future__ import annotations

import json
import sys

from slicejax.sensitivity import mre_gradient, normalised

__all__ = ["register", "library_sensitivities", "cmd_sensitivity"]


def library_sensitivities(materials, placement, n_extra: int = 2000, grid=None, n_points: int = 20000,
                          seed: int = 0, interp: str = "pchip", transform_kind: str = "log"):
    """{material: {param: elasticity}} and {material: MRE %} for library materials: one
    simulated acquisition each (n0 + ``n_extra`` samples on ``placement``), the gradient on
    a seeded subset of ``grid`` (default the full grid). Host driver of :func:`mre_gradient`."""
    from slicejax import pipeline
    from slicejax.grid import FULL_GRID, subset_points
    from slicejax.io.sources import resolve
    from slicejax.transform import TransformSpec

    grid = grid or FULL_GRID
    st = pipeline.structure_for(placement)
    q = subset_points(grid, n_points, seed)
    spec = TransformSpec(transform_kind)
    sens, mres = {}, {}
    for name in materials:
        model = resolve(name).brdf
        state = pipeline.simulate(model, st.n0 + n_extra, placement, transform=spec)
        tf = pipeline.value_transform(spec, state)
        mre, g = mre_gradient(model, st, state.measured, q, interp, tf)
        sens[name], mres[name] = normalised(model, g, mre), mre
    return sens, mres


def register(sub) -> None:
    p = sub.add_parser("sensitivity", help="elasticity of the MRE with respect to each material parameter, "
                       "over the library's materials of one model family (a figure)")
    p.add_argument("--out", required=True, help="figure file (PNG, PDF, SVG)")
    p.add_argument("--model", default="kurt", help="model family of the library materials (default kurt)")
    p.add_argument("--e-s", type=float, default=16.0, help="placement elevation step, degrees (default 16)")
    p.add_argument("--a-s", type=float, default=36.0, help="placement azimuthal step, degrees (default 36)")
    p.add_argument("--n-extra", type=int, default=2000, help="samples beyond n0 (default 2000)")
    p.add_argument("--points", type=int, default=20000, help="grid subset size (default 20000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_sensitivity)


def cmd_sensitivity(args) -> int:
    from slicejax.errors import UsageError
    from slicejax.io.files import atomic_path
    from slicejax.io.materials import library
    from slicejax.plotting import sensitivity_figure
    from slicejax.slices import Placement

    names = [n for n, s in library().items() if s.model == args.model]
    if not names:
        raise UsageError(f"--model {args.model}: no library material of that family")
    if not 2 <= args.points <= 10_000_000 or args.n_extra < 0:
        raise UsageError(f"--points {args.points} / --n-extra {args.n_extra}: expected 2..10,000,000 points "
                         "and n-extra >= 0")
    sens, mres = library_sensitivities(names, Placement(args.e_s, args.a_s), args.n_extra, n_points=args.points,
                                       seed=args.seed)
    with atomic_path(args.out) as tmp:
        sensitivity_figure(sens, mres).savefig(tmp, dpi=150, format=str(args.out).rsplit(".", 1)[-1])
    out = {"figure": str(args.out), "mre_percent": mres, "elasticity": sens}
    print(json.dumps(out) if args.json else f"wrote {args.out} ({len(names)} materials)",
          file=sys.stdout)
    return 0
