"""Rendering BRDFs: spheres and a flat patch seen at grazing under point lights, tone
mapping, and image comparison with CIEDE2000 and PSNR.

The core (:mod:`~slicejax.render.scene`, :mod:`~slicejax.render.shading`,
:mod:`~slicejax.render.lookup`, :mod:`~slicejax.render.color`,
:mod:`~slicejax.render.compare`) is pure JAX; figures come from
:func:`slicejax.plotting.render_figure` and the ``slicejax render`` command
(:mod:`slicejax.render.cli`) writes them.
"""

from .color import delta_e2000 as delta_e2000
from .color import srgb_to_lab as srgb_to_lab
from .compare import Comparison as Comparison
from .compare import compare as compare
from .compare import psnr as psnr
from .lookup import GridBRDF as GridBRDF
from .lookup import grid_brdf as grid_brdf
from .scene import LIGHT_KINDS as LIGHT_KINDS
from .scene import Lights as Lights
from .scene import Surface as Surface
from .scene import default_lights as default_lights
from .scene import patch_surface as patch_surface
from .scene import point_lights as point_lights
from .scene import ring_lights as ring_lights
from .scene import sphere_surface as sphere_surface
from .shading import Rendering as Rendering
from .shading import auto_exposure as auto_exposure
from .shading import render_batch as render_batch
from .shading import render_patch as render_patch
from .shading import render_sphere as render_sphere
from .shading import render_surface as render_surface
from .shading import render_views as render_views
from .shading import tonemap as tonemap

__all__ = [
    "Comparison",
    "GridBRDF",
    "LIGHT_KINDS",
    "Lights",
    "Rendering",
    "Surface",
    "auto_exposure",
    "compare",
    "default_lights",
    "delta_e2000",
    "grid_brdf",
    "patch_surface",
    "point_lights",
    "psnr",
    "render_batch",
    "render_patch",
    "render_sphere",
    "render_surface",
    "render_views",
    "ring_lights",
    "sphere_surface",
    "srgb_to_lab",
    "tonemap",
]
