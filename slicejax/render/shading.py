"""Shading a surface with a BRDF under point lights, and tone mapping. Pure JAX.

:func:`render_sphere` and :func:`render_patch` are the entry points for a BRDF given as a
callable on ONE direction pair in radians (the :class:`slicejax.brdf.BRDF` protocol; an
equinox module or any jittable function); they run wholly inside one ``jit``.
:func:`render_batch` shades from a host-side evaluator of many direction pairs at once
(e.g. a reconstruction from a measurement table, whose query geometry is precomputed on
the host), split into two jitted halves around it.

Radiance is in W/(m^2 sr) for the lights' intensities in W/sr; the BRDF is in 1/sr.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from slicejax.render.color import srgb_encode
from slicejax.render.scene import Lights, Surface, default_lights, patch_surface, sphere_surface

__all__ = [
    "Rendering",
    "local_directions",
    "shade",
    "render_surface",
    "render_sphere",
    "render_patch",
    "render_batch",
    "render_views",
    "luminance",
    "auto_exposure",
    "tonemap",
]

# cos(theta) below which a direction counts as at or below the horizon
_HORIZON = 1e-6


class Rendering(NamedTuple):
    """A rendered image.

    Attributes:
        radiance: (H, W, 3) linear radiance, W/(m^2 sr); 0 off the object.
        mask: (H, W) pixels showing the object.
    """

    radiance: Float[Array, "H W 3"]
    mask: Bool[Array, "H W"]


def _spherical(w_local):
    """(theta, phi) in radians of local unit vectors (..., 3); phi in [0, 2 pi)."""
    # arctan2 rather than arccos: accurate near the pole and several times cheaper on CPU
    theta = jnp.arctan2(jnp.hypot(w_local[..., 0], w_local[..., 1]), w_local[..., 2])
    phi = jnp.mod(jnp.arctan2(w_local[..., 1], w_local[..., 0]), 2 * jnp.pi)
    return theta, phi


def _to_local(surface: Surface, w):
    return jnp.stack(
        [jnp.sum(w * surface.tangent, -1), jnp.sum(w * surface.bitangent, -1), jnp.sum(w * surface.normal, -1)],
        axis=-1,
    )


def local_directions(surface: Surface, lights: Lights):
    """Direction pairs and irradiance of every light at every visible point.

    Returns:
        dirs: (L, Q, 4) theta_i, phi_i, theta_v, phi_v in radians (local frames).
        irradiance: (L, Q, 3) E = I cos(theta_i) / d^2 in W/m^2, 0 where the light or the
            camera is below the local horizon.
    """
    to_light = lights.position[:, None, :] - surface.position[None]  # (L, Q, 3)
    d2 = jnp.maximum(jnp.sum(to_light * to_light, axis=-1), 1e-30)
    wi = to_light * jax.lax.rsqrt(d2)[..., None]
    wi_l = jax.vmap(lambda w: _to_local(surface, w))(wi)
    wv_l = _to_local(surface, surface.view)
    ti, pi = _spherical(wi_l)
    tv, pv = _spherical(wv_l)
    tv, pv = jnp.broadcast_to(tv, ti.shape), jnp.broadcast_to(pv, ti.shape)
    dirs = jnp.stack([ti, pi, tv, pv], axis=-1)
    cos_i = wi_l[..., 2]
    lit = (cos_i > _HORIZON) & (wv_l[..., 2] > _HORIZON)[None]
    e = lights.intensity[:, None, :] * (jnp.where(lit, cos_i, 0.0) / d2)[..., None]
    return dirs, e


def shade(values: Float[Array, "L Q 3"], irradiance: Float[Array, "L Q 3"]) -> Float[Array, "Q 3"]:
    """Radiance: the sum over lights of BRDF value times irradiance (unlit terms are 0,
    whatever the BRDF returned there, so a NaN below the horizon cannot leak)."""
    return jnp.sum(jnp.where(irradiance > 0, values * irradiance, 0.0), axis=0)


def render_surface(brdf_fn: Callable, surface: Surface, lights: Lights) -> Rendering:
    """Shade a surface with a BRDF on one direction pair (radians) -> RGB (1/sr). Pure."""
    dirs, e = local_directions(surface, lights)
    vals = jax.vmap(brdf_fn)(dirs.reshape(-1, 4)).reshape(e.shape)
    return Rendering(surface.to_image(shade(vals, e)), surface.mask)


@eqx.filter_jit
def _render_sphere(brdf_fn, lights: Lights, size: int) -> Rendering:
    return render_surface(brdf_fn, sphere_surface(size, lights.position.dtype), lights)


@eqx.filter_jit
def _render_patch(brdf_fn, lights: Lights, size: int, view_theta_deg: float) -> Rendering:
    return render_surface(brdf_fn, patch_surface(size, view_theta_deg, lights.position.dtype), lights)


def _lights(lights, target: str, view_theta_deg: float = 75.0) -> Lights:
    if isinstance(lights, str):
        return default_lights(lights, target, view_theta_deg)
    return lights


def render_sphere(brdf_fn: Callable, size: int = 512, lights: str | Lights = "point") -> Rendering:
    """A unit sphere shaded by ``brdf_fn``, seen orthographically, N x N pixels.

    Args:
        brdf_fn: BRDF on one direction pair [theta_i, phi_i, theta_v, phi_v] in radians,
            returning RGB in 1/sr (jittable; an equinox module is traced as a PyTree, so a
            new material of the same structure reuses the compilation).
        size: image side N in pixels.
        lights: "point", "ring" or a :class:`Lights`.
    """
    return _render_sphere(brdf_fn, _lights(lights, "sphere"), int(size))


def render_patch(brdf_fn: Callable, size: int = 512, lights: str | Lights = "point",
                 view_theta_deg: float = 75.0) -> Rendering:
    """A flat patch seen at the viewing elevation ``view_theta_deg`` (degrees from its
    normal), filling an N x N image. Arguments as :func:`render_sphere`."""
    return _render_patch(brdf_fn, _lights(lights, "patch", view_theta_deg), int(size),
                         float(view_theta_deg))


_local_directions_jit = jax.jit(local_directions)
_sphere_surface_jit = jax.jit(sphere_surface, static_argnums=(0, 1))
_patch_surface_jit = jax.jit(patch_surface, static_argnums=(0, 1, 2))
_shade_jit = jax.jit(shade)


def render_batch(eval_batch: Callable, target: str = "sphere", size: int = 256,
                 lights: str | Lights = "point", view_theta_deg: float = 75.0) -> Rendering:
    """Shade with a host-side evaluator of many direction pairs at once.

    Args:
        eval_batch: maps direction pairs (Q, 4) in DEGREES (theta_i, phi_i, theta_v, phi_v)
            to values (Q, 3) in 1/sr (NumPy or JAX arrays); it only sees the pairs that are
            lit and visible.
        target: "sphere" or "patch".
        size, lights, view_theta_deg: as :func:`render_sphere` / :func:`render_patch`.
    """
    lt = _lights(lights, target, view_theta_deg)
    if target == "sphere":
        surface = _sphere_surface_jit(int(size), lt.position.dtype)
    elif target == "patch":
        surface = _patch_surface_jit(int(size), float(view_theta_deg), lt.position.dtype)
    else:
        raise ValueError(f"target = {target!r}; expected 'sphere' or 'patch'")
    dirs, e = _local_directions_jit(surface, lt)
    lit = np.asarray(jnp.any(e > 0, axis=-1)).reshape(-1)
    d = np.rad2deg(np.asarray(dirs, np.float64).reshape(-1, 4)[lit])
    vals = np.zeros((lit.size, 3), np.asarray(e).dtype)
    if len(d):
        vals[lit] = np.asarray(eval_batch(d))
    radiance = _shade_jit(jnp.asarray(vals.reshape(e.shape)), e)
    return Rendering(surface.to_image(radiance), surface.mask)


def luminance(rgb: Float[Array, "... 3"]) -> Float[Array, "..."]:
    """Relative luminance Y of linear sRGB (the Y row of the sRGB matrix)."""
    return rgb @ jnp.asarray([0.2126729, 0.7151522, 0.0721750], dtype=jnp.result_type(rgb, jnp.float32))


def auto_exposure(r: Rendering, percentile: float = 99.0) -> Float[Array, ""]:
    """An exposure that maps the ``percentile`` of the object's luminance to 1 (so a small
    fraction of highlight pixels is compressed by the tone curve, the rest is linear)."""
    y = jnp.where(r.mask, luminance(r.radiance), jnp.nan)
    p = jnp.nanpercentile(y, percentile)
    return 1.0 / jnp.where(p > 0, p, 1.0)


def tonemap(radiance: Float[Array, "H W 3"], exposure, white: float = 4.0,
            background: float = 0.0, mask=None) -> Float[Array, "H W 3"]:
    """Linear radiance -> encoded sRGB display values in [0, 1].

    ``x = exposure * radiance`` goes through the extended Reinhard curve
    ``x (1 + x / white^2) / (1 + x)`` per channel (1 at ``x = white``; near-linear for
    small x), then the sRGB transfer function. Pixels outside ``mask`` get ``background``.
    """
    x = jnp.maximum(radiance * exposure, 0.0)
    y = x * (1.0 + x / white**2) / (1.0 + x)
    out = srgb_encode(y)
    if mask is not None:
        out = jnp.where(mask[..., None], out, background)
    return out


def render_views(brdf_fn: Callable, size: int = 512, lights: str = "point",
                 view_theta_deg: float = 75.0,
                 progress: Callable[[int, int], None] | None = None) -> dict[str, Rendering]:
    """The standard views of a BRDF: {"sphere": ..., "patch": ...} (the patch seen at
    ``view_theta_deg``), each under the shipped ``lights`` set-up for it. ``progress``, when
    given, is called with (views done, views) once each view is computed."""
    jobs = {
        "sphere": lambda: render_sphere(brdf_fn, size, lights),
        "patch": lambda: render_patch(brdf_fn, size, lights, view_theta_deg),
    }
    out = {}
    for i, (name, job) in enumerate(jobs.items(), 1):
        out[name] = job()
        if progress is not None:
            jax.block_until_ready(out[name])  # a view counts once computed, not once dispatched
            progress(i, len(jobs))
    return out
