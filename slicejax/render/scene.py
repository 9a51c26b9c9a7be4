"""Scene geometry for the renderer: a unit sphere and a flat patch seen at grazing, under
point lights. Pure JAX.

World frame: the camera is orthographic, looks down -z (so the direction towards it is
+z everywhere), image x to the right, y up; pixel (row r, column c) of an N x N image
samples x = (2c + 1)/N - 1, y = 1 - (2r + 1)/N.

Every surface point carries a local frame (tangent t, bitangent b, normal n) in which the
BRDF's direction pairs are expressed: t is the anisotropy axis, phi = 0 (docs/conventions.md). On the
sphere t follows the circles of latitude around the image's vertical axis, as a lathe
would brush it; on the patch t is the image's horizontal axis.

Only the pixels that show the object are shaded (a :class:`Surface` is a list of visible
points with their pixel indices), so a sphere costs pi/4 of its image.

A point light at position p with radiant intensity I (W/sr, per RGB channel) gives a
surface point x the irradiance E = I cos(theta_i) / |p - x|^2 (W/m^2); the reflected
radiance towards the camera is f(omega_i, omega_v) E.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

__all__ = ["Surface", "Lights", "sphere_surface", "patch_surface", "point_lights", "ring_lights",
           "default_lights", "LIGHT_KINDS"]

LIGHT_KINDS = ("point", "ring")


class Surface(eqx.Module):
    """The visible points of an object, one per pixel that shows it (Q of them).

    Attributes:
        position: (Q, 3) world position of each visible point.
        normal, tangent, bitangent: (Q, 3) its local frame (unit vectors).
        view: (Q, 3) unit vector towards the camera.
        pixel: (Q,) flat index (row * W + column) of its pixel.
        shape: the image's (H, W).
    """

    position: Float[Array, "Q 3"]
    normal: Float[Array, "Q 3"]
    tangent: Float[Array, "Q 3"]
    bitangent: Float[Array, "Q 3"]
    view: Float[Array, "Q 3"]
    pixel: Int[Array, " Q"]
    shape: tuple[int, int] = eqx.field(static=True)

    @property
    def mask(self) -> Bool[Array, "H W"]:
        """(H, W) True where a pixel shows the object."""
        H, W = self.shape
        return jnp.zeros(H * W, bool).at[self.pixel].set(True).reshape(H, W)

    def to_image(self, values: Float[Array, "Q C"], background=0.0) -> Float[Array, "H W C"]:
        """Scatter per-point values into an (H, W, C) image."""
        H, W = self.shape
        img = jnp.full((H * W,) + values.shape[1:], background, values.dtype)
        return img.at[self.pixel].set(values).reshape((H, W) + values.shape[1:])


class Lights(NamedTuple):
    """Point lights. Positions in world units, intensities in W/sr per RGB channel."""

    position: Float[Array, "L 3"]
    intensity: Float[Array, "L 3"]


def _pixel_coords(size: int):
    """Host-side pixel-centre coordinates (x, y) of an N x N image, flattened row-major."""
    s = (2.0 * np.arange(size) + 1.0) / size - 1.0
    x = np.broadcast_to(s[None, :], (size, size)).ravel()
    y = np.broadcast_to(-s[:, None], (size, size)).ravel()
    return x, y


def _normalize(v, eps=1e-12):
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), eps)


def sphere_surface(size: int, dtype=jnp.float32) -> Surface:
    """A unit sphere at the origin filling an N x N image (N = size, static)."""
    x, y = _pixel_coords(size)
    # which pixels show the sphere depends on the size alone: fix it on the host so only
    # those ~pi/4 of the pixels are shaded
    pixel = np.flatnonzero(x * x + y * y < 1.0)
    x = jnp.asarray(x[pixel], dtype)
    y = jnp.asarray(y[pixel], dtype)
    z = jnp.sqrt(jnp.clip(1.0 - x * x - y * y, 0.0, 1.0))
    n = jnp.stack([x, y, z], axis=-1)
    # tangent along the latitude circles: e_y x n, degenerate only at the poles (0, +-1, 0),
    # which lie on the silhouette, outside every pixel's centre
    t = _normalize(jnp.stack([z, jnp.zeros_like(z), -x], axis=-1))
    b = jnp.cross(n, t)
    view = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], dtype), n.shape)
    return Surface(n, n, t, b, view, jnp.asarray(pixel, jnp.int32), (size, size))


def patch_surface(size: int, view_theta_deg: float = 75.0, dtype=jnp.float32) -> Surface:
    """An unbounded flat patch through the origin, tilted so that the camera sees it at the
    viewing elevation ``view_theta_deg`` (degrees from its normal); it fills the image."""
    g = np.deg2rad(float(view_theta_deg))
    x, y = _pixel_coords(size)
    x, y = jnp.asarray(x, dtype), jnp.asarray(y, dtype)
    n0 = jnp.asarray([0.0, np.sin(g), np.cos(g)], dtype)
    # the orthographic ray through (x, y) meets the plane n0 . p = 0 at this depth
    z = -(n0[1] * y) / n0[2]
    pos = jnp.stack([x, y, z], axis=-1)
    n = jnp.broadcast_to(n0, pos.shape)
    t = jnp.broadcast_to(jnp.asarray([1.0, 0.0, 0.0], dtype), pos.shape)
    b = jnp.broadcast_to(jnp.cross(n0, t[0]), pos.shape)
    view = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], dtype), pos.shape)
    return Surface(pos, n, t, b, view, jnp.arange(size * size, dtype=jnp.int32), (size, size))


def point_lights(directions, distance: float = 6.0, irradiance=np.pi) -> Lights:
    """Point lights at ``distance`` along unit ``directions`` (L, 3) from the origin, each
    with the intensity that gives ``irradiance`` (W/m^2, scalar or per channel) at the
    origin under normal incidence. The default pi makes a Lambertian surface of albedo rho
    reflect radiance rho cos(theta_i) there."""
    d = np.asarray(directions, np.float64).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    e = np.broadcast_to(np.asarray(irradiance, np.float64), (3,))
    inten = np.broadcast_to(e * distance**2, (len(d), 3))
    return Lights(jnp.asarray(d * distance), jnp.asarray(inten))


def ring_lights(axis, cone_deg: float, count: int = 8, distance: float = 6.0,
                irradiance=np.pi) -> Lights:
    """``count`` point lights evenly spaced on a cone of half-angle ``cone_deg`` (degrees)
    around the unit ``axis``, sharing ``irradiance`` (total, W/m^2) equally."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(a, helper)
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    c = np.deg2rad(cone_deg)
    ang = 2 * np.pi * np.arange(count) / count
    dirs = (np.cos(c) * a[None] + np.sin(c) * (np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v))
    e = np.asarray(irradiance, np.float64) / count
    return point_lights(dirs, distance, e)


def default_lights(kind: str, target: str = "sphere", view_theta_deg: float = 75.0) -> Lights:
    """The shipped lighting set-ups.

    Args:
        kind: "point" (one key light) or "ring" (eight lights on a cone, which sweeps the
            highlight of an anisotropic material round the object).
        target: "sphere" or "patch". For the patch the lights sit around the mirror
            direction of the camera, where a glossy surface seen at grazing shows its
            highlight.
        view_theta_deg: the patch's viewing elevation (degrees).
    """
    if kind not in LIGHT_KINDS:
        raise ValueError(f"lights = {kind!r}; expected one of {', '.join(LIGHT_KINDS)}")
    if target == "sphere":
        if kind == "point":
            return point_lights([[-0.55, 0.6, 1.0]])
        return ring_lights([0.0, 0.0, 1.0], cone_deg=40.0)
    if target != "patch":
        raise ValueError(f"target = {target!r}; expected 'sphere' or 'patch'")
    g = np.deg2rad(view_theta_deg)
    mirror = np.array([0.0, np.sin(2 * g), np.cos(2 * g)])  # view (0, 0, 1) mirrored about n
    if kind == "point":
        return point_lights([mirror], distance=3.0)
    normal = np.array([0.0, np.sin(g), np.cos(g)])
    # the ring keeps the mirror direction's elevation and sweeps its azimuth about n
    return ring_lights(normal, cone_deg=view_theta_deg, count=8, distance=3.0)
