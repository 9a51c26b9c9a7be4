"""``slicejax render``: sphere and grazing-patch renderings of a BRDF, optionally side by
side with a reference, a scaled difference image, and CIEDE2000 and PSNR in the caption.

File I/O and argument handling only; the rendering is :mod:`slicejax.render`, the figure
:func:`slicejax.plotting.render_figure`.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from slicejax.io.files import atomic_path, check_output

__all__ = ["register", "cmd_render", "load_brdf"]

MAX_SIZE = 4096
MAX_SPP = 4096


def load_brdf(spec: str, option: str = "--material"):
    """A BRDF from a command-line name (given with ``option``): a dense BRDF.h5, a FIT.h5, a
    measured .bsdf file or a library material name (or material .toml). Returns (name, brdf)."""
    from slicejax.cli.main import UserError
    from slicejax.io.sources import SourceError, load_source

    try:
        src = load_source(spec)
    except SourceError as e:
        raise UserError(f"{option} {e}") from None
    return src.name, src.brdf


def _views(args, spec: str, brdf, bar=None):
    """The renderings of one BRDF with the chosen engine (each view one unit of ``bar``)."""
    if args.engine == "mitsuba":
        from slicejax.render.mitsuba_render import mitsuba_views

        views = mitsuba_views(spec, args.size, args.lights, spp=args.spp)
        if bar is not None:
            bar.update(len(views))
        return views
    from slicejax.render import render_views

    return render_views(brdf, args.size, args.lights, args.patch_theta,
                        progress=None if bar is None else lambda done, total: bar.update())


def _view_count(args) -> int:
    return 1 if args.engine == "mitsuba" else 2


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def cmd_render(args) -> int:
    import json

    import numpy as np

    from slicejax.cli import UserError
    from slicejax.io.progress import progress
    from slicejax.plotting import render_figure
    from slicejax.render import auto_exposure, compare, tonemap

    t0 = time.perf_counter()
    given = [x for x in (args.brdf, args.material, args.bsdf) if x is not None]
    if len(given) != 1:
        raise UserError("give exactly one of BRDF.h5, --material NAME or --bsdf FILE")
    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise UserError(f"--out {args.out}: the output must be a .png file")
    if not 16 <= args.size <= MAX_SIZE:
        raise UserError(f"--size {args.size}: must be between 16 and {MAX_SIZE} pixels")
    if not 1 <= args.spp <= MAX_SPP:
        raise UserError(f"--spp {args.spp}: must be between 1 and {MAX_SPP} samples per pixel")
    if not 0.0 <= args.patch_theta < 90.0:
        raise UserError(f"--patch-theta {args.patch_theta:g}: must be in [0, 90) degrees")
    if not 0 < args.scale < float("inf"):
        raise UserError(f"--scale {args.scale:g}: must be a finite number > 0")
    if not 0.0 <= args.background <= 1.0:
        raise UserError(f"--background {args.background:g}: must be a display value in [0, 1]")
    check_output(out, (args.brdf, args.material, args.bsdf, args.reference), "--out")
    if args.brdf is not None:
        if Path(args.brdf).suffix.lower() not in (".h5", ".hdf5"):
            raise UserError(f"{args.brdf}: expected a dense BRDF .h5 file (or use --material / --bsdf)")
        if not Path(args.brdf).is_file():
            raise UserError(f"{args.brdf}: no such file")
        name, brdf = load_brdf(args.brdf, "--brdf")
    elif args.material is not None:
        name, brdf = load_brdf(args.material)
    else:
        from slicejax.cli.main import source

        src = source(bsdf=args.bsdf)
        name, brdf = src.name, src.brdf
    ref_name = ref = None
    if args.reference is not None:
        rp = Path(args.reference)
        if rp.suffix.lower() in (".h5", ".hdf5", ".bsdf") and not rp.is_file():
            raise UserError(f"--reference {args.reference}: no such file")
        if rp.is_file() and rp.suffix.lower() not in (".h5", ".hdf5", ".bsdf", ".toml"):
            raise UserError(f"--reference {args.reference}: expected a BRDF .h5, a .bsdf file or a "
                            "material name")
        ref_name, ref = load_brdf(args.reference, "--reference")

    _log(f"render {name}: {args.size}x{args.size}, lights {args.lights}"
         + (f", reference {ref_name}" if ref is not None else ""))
    # views of the test (and the reference), then the figure
    bar = progress("render", _view_count(args) * (1 if ref is None else 2) + 1, unit="steps")
    bar.note("views")
    views = _views(args, args.brdf or args.material or args.bsdf, brdf, bar)
    labels = {"sphere": "sphere", "patch": f"patch seen at {args.patch_theta:g} deg"}
    result = {"path": str(out), "source": name, "size": args.size, "lights": args.lights}
    def backdrop(img, mask):  # grey behind the object, so dark materials keep a silhouette
        return np.where(np.asarray(mask)[..., None], np.asarray(img), args.background)

    bar.note("figure")
    if ref is None:
        imgs = [backdrop(tonemap(r.radiance, auto_exposure(r)), r.mask) for r in views.values()]
        fig = render_figure([(name, imgs)], row_labels=[labels[k] for k in views],
                            title=f"{name} ({args.lights} lights)")
    else:
        bar.note("reference views")
        ref_views = _views(args, args.reference, ref, bar)
        cols = {"reference": [], "test": [], "diff": []}
        lines = []
        result.update(reference=ref_name, delta_e2000={}, psnr_db={})
        for k in views:
            c = compare(ref_views[k], views[k], scale=args.scale)
            cols["reference"].append(backdrop(c.reference, ref_views[k].mask))
            cols["test"].append(backdrop(c.test, views[k].mask))
            cols["diff"].append(np.asarray(c.difference))
            de, p95, ps = float(c.delta_e_mean), float(c.delta_e_p95), float(c.psnr_db)
            result["delta_e2000"][k] = {"mean": de, "p95": p95}
            result["psnr_db"][k] = ps
            lines.append(f"{labels[k]}: ΔE2000 mean {de:.2f} (95th pct {p95:.2f}), PSNR {ps:.1f} dB")
        fig = render_figure(
            [(f"reference: {ref_name}", cols["reference"]), (name, cols["test"]),
             (f"|difference| x {args.scale:g}", cols["diff"])],
            row_labels=[labels[k] for k in views], caption="\n".join(lines),
            title=f"{name} against {ref_name} ({args.lights} lights, shared exposure)",
        )
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png")
    bar.update(note="")
    bar.close()
    result["seconds"] = time.perf_counter() - t0
    if args.json:
        print(json.dumps(result))
    else:
        print(f"wrote {out}" + ("" if ref is None else "  (" + "; ".join(lines) + ")"))
    return 0


def register(subparsers) -> None:
    """Add the ``render`` command to the CLI's subparsers."""
    p = subparsers.add_parser(
        "render", help="sphere and grazing-patch renderings of a BRDF (PNG)",
        description="Render a unit sphere and a flat patch seen at grazing, shaded by a BRDF under "
        "point lights and tone-mapped; with --reference, side by side with the reference and a "
        "scaled difference image, CIEDE2000 and PSNR in the caption. A dense BRDF.h5 is looked up "
        "multilinearly (phi periodic); directions beyond its last elevation take the value there.",
    )
    p.add_argument("brdf", nargs="?", metavar="BRDF.h5", help="dense BRDF file")
    p.add_argument("--material", help="library material name (see `slicejax materials`) or a .toml")
    p.add_argument("--bsdf", help="measured RGL .bsdf file")
    p.add_argument("--out", required=True, metavar="PNG", help="output image (.png, written atomically)")
    p.add_argument("--lights", choices=("point", "ring"), default="point",
                   help="one key light, or eight lights on a ring (default point)")
    p.add_argument("--reference", metavar="SRC",
                   help="compare against this BRDF: a BRDF.h5, a .bsdf file or a material name")
    p.add_argument("--size", type=int, default=512, help="image side in pixels (default 512)")
    p.add_argument("--patch-theta", type=float, default=75.0, dest="patch_theta",
                   help="viewing elevation of the flat patch, degrees from its normal (default 75)")
    p.add_argument("--scale", type=float, default=8.0, help="gain of the difference image (default 8)")
    p.add_argument("--background", type=float, default=0.15,
                   help="grey level behind the sphere, display value in [0, 1] (default 0.15)")
    p.add_argument("--engine", choices=("jax", "mitsuba"), default="jax",
                   help="renderer: slicejax's JAX shading (default) or Mitsuba 3 through the slicejax "
                   "plugin (sphere only; a material or fit is tabulated first, docs/mitsuba.md)")
    p.add_argument("--spp", type=int, default=16, help="samples per pixel with --engine mitsuba (default 16)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_render)
