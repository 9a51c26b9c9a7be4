"""A sphere rendered by Mitsuba 3 through a BSDF plugin (``slicejax render --engine
mitsuba``): slicejax's own sphere scene (:mod:`slicejax.render.scene`) rebuilt as a
Mitsuba scene.

The unit sphere at the origin fills the image of an orthographic camera looking down -z;
point lights as in :func:`slicejax.render.scene.point_lights` (the default: one key
light); Mitsuba's ``direct`` integrator with emitter samples only, so with point lights a
pixel's value depends on its camera rays alone, not on the BSDF's sampling. The sphere's
pole is the image's vertical axis, so its tangent (``dp_du``) runs along the circles of
latitude round that axis, as slicejax's sphere's does (up to its sign, i.e. phi + 180 deg).
"""

from __future__ import annotations

import functools
import os

import numpy as np

__all__ = ["sphere_scene", "render_sphere", "pick_variant", "variant_works", "bsdf_dict", "mitsuba_views"]


_PROBE = ("import mitsuba as mi, drjit as dr; mi.set_variant({v!r}); "
          "x = dr.maximum(mi.Float([1, 2]), 1.5) + dr.atan2(mi.Float([1.0]), mi.Float([2.0])); dr.eval(x)")


@functools.cache
def variant_works(variant: str) -> bool:
    """Whether a vectorised Mitsuba variant compiles a kernel here, probed in a subprocess:
    Dr.Jit's LLVM backend aborts the process on an LLVM that cannot lower fminimum /
    fmaximum (LLVM 15's x86 backend), built-in plugins included."""
    import subprocess
    import sys

    if variant.startswith("scalar"):
        return True
    try:
        return subprocess.run([sys.executable, "-c", _PROBE.format(v=variant)], capture_output=True,
                              timeout=120).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def pick_variant(prefer: tuple[str, ...] = ("cuda_ad_rgb", "llvm_ad_rgb", "scalar_rgb")) -> str:
    """``$SLICEJAX_MITSUBA_VARIANT`` if set, else the first installed variant of ``prefer``
    that runs here (:func:`variant_works`)."""
    import mitsuba as mi

    if os.environ.get("SLICEJAX_MITSUBA_VARIANT"):
        return os.environ["SLICEJAX_MITSUBA_VARIANT"]
    have = mi.variants()
    for v in prefer:
        if v in have and variant_works(v):
            return v
    raise RuntimeError(f"none of the Mitsuba variants {prefer} runs here (installed: {have})")


def sphere_scene(bsdf: dict, size: int = 64, spp: int = 4, seed: int = 0, lights=None) -> dict:
    """The Mitsuba scene dict of the sphere with ``bsdf`` (a plugin dict, e.g.
    ``{"type": "slicejax", "filename": "brdf.h5"}`` or ``{"type": "measured", ...}``).
    ``lights``: a :class:`slicejax.render.scene.Lights` (default: the point key light)."""
    import mitsuba as mi

    from slicejax.render.scene import default_lights

    lights = default_lights("point") if lights is None else lights
    T = mi.ScalarTransform4f
    scene = {
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
        "sensor": {
            "type": "orthographic",
            "to_world": T().look_at(origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0]),
            "sampler": {"type": "independent", "sample_count": int(spp), "seed": int(seed)},
            "film": {"type": "hdrfilm", "width": int(size), "height": int(size),
                     "pixel_format": "rgb", "rfilter": {"type": "box"}},
        },
        # local z (the pole) along world y: dp_du follows latitude circles round the image's vertical
        "sphere": {"type": "sphere", "to_world": T().rotate([1, 0, 0], -90), "bsdf": bsdf},
    }
    for k, (p, inten) in enumerate(zip(np.asarray(lights.position), np.asarray(lights.intensity))):
        scene[f"light{k}"] = {"type": "point", "position": [float(x) for x in p],
                              "intensity": {"type": "rgb", "value": [float(x) for x in inten]}}
    return scene


def render_sphere(bsdf: dict, size: int = 64, spp: int = 4, seed: int = 0, lights=None,
                  variant: str | None = None) -> np.ndarray:
    """Linear RGB radiance (size, size, 3), float32, of the sphere scene. Sets ``variant``
    (default :func:`pick_variant`) and registers the slicejax plugin in it."""
    import mitsuba as mi

    from slicejax.mitsuba import register

    mi.set_variant(variant or pick_variant())
    register()
    scene = mi.load_dict(sphere_scene(bsdf, size, spp, seed, lights))
    img = mi.render(scene, spp=int(spp), seed=int(seed))
    return np.asarray(img, np.float32)[..., :3]


def bsdf_dict(spec: str, grid=None, workdir=None, swap: bool = True) -> dict:
    """The Mitsuba BSDF dict for a command-line source: a BRDF.h5 through the slicejax
    plugin, a measured RGL .bsdf through Mitsuba's ``measured`` plugin, anything else
    (:func:`slicejax.io.sources.load_source`) tabulated on ``grid`` (default the full grid)
    into ``workdir`` (default a temporary folder) and then through the plugin. ``swap``
    (the plugin's property; default True) puts the light at (theta_i, phi_i) as
    slicejax's own renderer does; the ``measured`` plugin keeps Mitsuba's roles."""
    import tempfile
    from pathlib import Path

    from slicejax.io.fit_file import FitFormatError, input_kind

    p = Path(spec)
    if p.suffix.lower() == ".bsdf" and p.is_file():
        return {"type": "measured", "filename": str(p)}
    if p.suffix.lower() in (".h5", ".hdf5") and p.is_file():
        try:
            if input_kind(p) == "brdf":
                return {"type": "slicejax", "filename": str(p), "swap": swap}
        except FitFormatError:
            pass
    from slicejax.mitsuba import tabulate_source

    folder = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="slicejax-mitsuba-"))
    out = tabulate_source(spec, folder / f"{p.stem or 'source'}.h5", grid)
    return {"type": "slicejax", "filename": str(out), "swap": swap}


def mitsuba_views(spec: str, size: int = 512, lights: str = "point", spp: int = 16, seed: int = 0,
                  grid=None, variant: str | None = None) -> dict:
    """``{"sphere": Rendering}`` of a source rendered by Mitsuba (the counterpart of
    :func:`slicejax.render.render_views` for ``slicejax render --engine mitsuba``; no
    patch view). The mask is the pixels whose centre shows the sphere, as in
    :func:`slicejax.render.scene.sphere_surface`."""
    import jax.numpy as jnp

    from slicejax.render.scene import default_lights
    from slicejax.render.shading import Rendering

    img = render_sphere(bsdf_dict(spec, grid), size, spp, seed, default_lights(lights), variant)
    c = (2 * np.arange(size) + 1) / size - 1
    x, y = np.meshgrid(c, -c)
    mask = x * x + y * y < 1.0
    return {"sphere": Rendering(jnp.asarray(np.where(mask[..., None], img, 0.0)), jnp.asarray(mask))}
