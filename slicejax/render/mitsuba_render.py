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

import numpy as np

__all__ = ["sphere_scene", "render_sphere", "pick_variant"]


def pick_variant(prefer: tuple[str, ...] = ("llvm_ad_rgb", "scalar_rgb")) -> str:
    """The first installed Mitsuba variant of ``prefer``."""
    import mitsuba as mi

    have = mi.variants()
    for v in prefer:
        if v in have:
            return v
    raise RuntimeError(f"none of the Mitsuba variants {prefer} is installed (have {have})")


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
