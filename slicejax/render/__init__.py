"""Rendering BRDFs: spheres and a flat patch seen at grazing under point lights, tone
mapping, and image comparison with CIEDE2000 and PSNR.

The core (:mod:`~slicejax.render.scene`, :mod:`~slicejax.render.shading`,
:mod:`~slicejax.render.lookup`, :mod:`~slicejax.render.color`,
:mod:`~slicejax.render.compare`) is pure JAX; figures come from
:func:`slicejax.plotting.render_figure` and the ``slicejax render`` command
(:mod:`slicejax.render.cli`) writes them.
"""

# Names resolve on first use (PEP 562), so the CLI can import this package's command module
# without loading JAX-heavy submodules it does not run.
import importlib as _importlib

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


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(_importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
