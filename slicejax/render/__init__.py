"""Rendering BRDFs: spheres and a flat patch seen at grazing under point lights, tone
mapping, and image comparison with CIEDE2000 and PSNR.

The core (:mod:`~slicejax.render.scene`, :mod:`~slicejax.render.shading`,
:mod:`~slicejax.render.lookup`, :mod:`~slicejax.render.color`,
:mod:`~slicejax.render.compare`) is pure JAX; figures come from
:func:`slicejax.plotting.render_figure` and the ``slicejax render`` command
(:mod:`slicejax.cli.render`) writes them.
"""

# Names resolve on first use, so the CLI can import this package's command module without
# loading JAX-heavy submodules it does not run.
from slicejax._lazy import lazy_exports

_EXPORTS = {
    "delta_e2000": "color",
    "srgb_to_lab": "color",
    "Comparison": "compare",
    "compare": "compare",
    "psnr": "compare",
    "GridBRDF": "lookup",
    "grid_brdf": "lookup",
    "LIGHT_KINDS": "scene",
    "Lights": "scene",
    "Surface": "scene",
    "default_lights": "scene",
    "patch_surface": "scene",
    "point_lights": "scene",
    "ring_lights": "scene",
    "sphere_surface": "scene",
    "Rendering": "shading",
    "auto_exposure": "shading",
    "render_batch": "shading",
    "render_patch": "shading",
    "render_sphere": "shading",
    "render_surface": "shading",
    "render_views": "shading",
    "tonemap": "shading",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
