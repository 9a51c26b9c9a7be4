"""Colour science for comparing renderings: sRGB -> CIE XYZ -> CIELAB, and CIEDE2000.

All functions are pure JAX, elementwise over leading axes (the last axis holds the three
components), and jit/vmap-able.

* sRGB: IEC 61966-2-1 transfer function and primaries, D65 white. Display values are
  encoded sRGB in [0, 1]; "linear" values are the same primaries before the transfer curve.
* CIELAB: CIE 15 with the reference white of the sRGB matrix (D65, Y = 1), so sRGB white
  maps to exactly L* = 100, a* = b* = 0.
* CIEDE2000: Sharma, Wu & Dalal, "The CIEDE2000 color-difference formula: implementation
  notes, supplementary test data, and mathematical observations", Color Res. Appl. 30(1),
  21-30 (2005), Eqs. (1)-(22), with k_L = k_C = k_H = 1 by default.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = [
    "SRGB_TO_XYZ",
    "srgb_decode",
    "srgb_encode",
    "linear_srgb_to_xyz",
    "xyz_to_lab",
    "srgb_to_lab",
    "delta_e2000",
]

# sRGB (linear, D65) -> XYZ. The IEC 61966-2-1 matrix to 7 digits (as tabulated by
# B. Lindbloom); its row sums are the D65 white used for Lab below.
SRGB_TO_XYZ = (
    (0.4124564, 0.3575761, 0.1804375),
    (0.2126729, 0.7151522, 0.0721750),
    (0.0193339, 0.1191920, 0.9503041),
)


def srgb_decode(c: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """Encoded sRGB in [0, 1] -> linear sRGB (IEC 61966-2-1 transfer function)."""
    c = jnp.asarray(c)
    return jnp.where(c <= 0.04045, c / 12.92, ((jnp.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4)


def srgb_encode(x: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """Linear sRGB -> encoded sRGB; values are clipped to [0, 1] first (a display cannot
    show more)."""
    x = jnp.clip(jnp.asarray(x), 0.0, 1.0)
    return jnp.where(x <= 0.0031308, 12.92 * x, 1.055 * jnp.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055)


def linear_srgb_to_xyz(rgb: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """Linear sRGB -> CIE XYZ (Y = 1 for white)."""
    m = jnp.asarray(SRGB_TO_XYZ, dtype=jnp.result_type(rgb, jnp.float32))
    return jnp.einsum("ij,...j->...i", m, rgb)


def xyz_to_lab(xyz: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """CIE XYZ -> CIELAB (L*, a*, b*) relative to the D65 white of :data:`SRGB_TO_XYZ`."""
    white = jnp.sum(jnp.asarray(SRGB_TO_XYZ, dtype=jnp.result_type(xyz, jnp.float32)), axis=1)
    t = xyz / white
    eps = (6.0 / 29.0) ** 3
    # the cube root is taken of the clamped value so the unused branch stays finite
    f = jnp.where(t > eps, jnp.cbrt(jnp.maximum(t, eps)), t / (3 * (6.0 / 29.0) ** 2) + 4.0 / 29.0)
    L = 116.0 * f[..., 1] - 16.0
    a = 500.0 * (f[..., 0] - f[..., 1])
    b = 200.0 * (f[..., 1] - f[..., 2])
    return jnp.stack([L, a, b], axis=-1)


def srgb_to_lab(c: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """Encoded sRGB display values in [0, 1] -> CIELAB."""
    return xyz_to_lab(linear_srgb_to_xyz(srgb_decode(c)))


def delta_e2000(
    lab1: Float[Array, "... 3"],
    lab2: Float[Array, "... 3"],
    k_l: float = 1.0,
    k_c: float = 1.0,
    k_h: float = 1.0,
) -> Float[Array, "..."]:
    """CIEDE2000 colour difference ΔE00 between CIELAB colours (Sharma et al. 2005).

    Args:
        lab1, lab2: (..., 3) L*, a*, b*; broadcast against each other.
        k_l, k_c, k_h: parametric weighting factors (1 for the reference conditions).

    Returns:
        ΔE00, shape (...,), dimensionless (1 is about a just-noticeable difference).
    """
    lab1, lab2 = jnp.broadcast_arrays(jnp.asarray(lab1), jnp.asarray(lab2))
    L1, a1, b1 = lab1[..., 0], lab1[..., 1], lab1[..., 2]
    L2, a2, b2 = lab2[..., 0], lab2[..., 1], lab2[..., 2]
    deg = jnp.pi / 180.0
    p25 = 25.0**7

    c_bar = 0.5 * (jnp.hypot(a1, b1) + jnp.hypot(a2, b2))
    g = 0.5 * (1.0 - jnp.sqrt(c_bar**7 / (c_bar**7 + p25)))  # Eq. (3)
    a1p, a2p = (1.0 + g) * a1, (1.0 + g) * a2
    c1p, c2p = jnp.hypot(a1p, b1), jnp.hypot(a2p, b2)

    def hue(ap, b):  # Eq. (7): h' in [0, 360), 0 for a neutral colour
        h = jnp.mod(jnp.arctan2(b, ap) / deg, 360.0)
        return jnp.where((ap == 0) & (b == 0), 0.0, h)

    h1p, h2p = hue(a1p, b1), hue(a2p, b2)
    neutral = c1p * c2p == 0

    dl = L2 - L1
    dc = c2p - c1p
    dh = h2p - h1p  # Eq. (10): the hue difference taken the short way round
    dh = jnp.where(dh > 180.0, dh - 360.0, jnp.where(dh < -180.0, dh + 360.0, dh))
    dh = jnp.where(neutral, 0.0, dh)
    dH = 2.0 * jnp.sqrt(c1p * c2p) * jnp.sin(0.5 * dh * deg)

    l_bar = 0.5 * (L1 + L2)
    cp_bar = 0.5 * (c1p + c2p)
    hsum = h1p + h2p  # Eq. (14): the mean hue, also the short way round
    h_bar = jnp.where(
        jnp.abs(h1p - h2p) <= 180.0,
        0.5 * hsum,
        jnp.where(hsum < 360.0, 0.5 * (hsum + 360.0), 0.5 * (hsum - 360.0)),
    )
    h_bar = jnp.where(neutral, hsum, h_bar)

    t = (
        1.0
        - 0.17 * jnp.cos((h_bar - 30.0) * deg)
        + 0.24 * jnp.cos(2.0 * h_bar * deg)
        + 0.32 * jnp.cos((3.0 * h_bar + 6.0) * deg)
        - 0.20 * jnp.cos((4.0 * h_bar - 63.0) * deg)
    )
    d_theta = 30.0 * jnp.exp(-(((h_bar - 275.0) / 25.0) ** 2))
    r_c = 2.0 * jnp.sqrt(cp_bar**7 / (cp_bar**7 + p25))
    s_l = 1.0 + 0.015 * (l_bar - 50.0) ** 2 / jnp.sqrt(20.0 + (l_bar - 50.0) ** 2)
    s_c = 1.0 + 0.045 * cp_bar
    s_h = 1.0 + 0.015 * cp_bar * t
    r_t = -jnp.sin(2.0 * d_theta * deg) * r_c

    tl, tc, th = dl / (k_l * s_l), dc / (k_c * s_c), dH / (k_h * s_h)
    return jnp.sqrt(jnp.maximum(tl**2 + tc**2 + th**2 + r_t * tc * th, 0.0))
