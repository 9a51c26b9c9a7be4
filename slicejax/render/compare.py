"""Comparing a rendering with a reference: display images, a scaled difference image,
CIEDE2000 and PSNR. Pure JAX.

Both renderings are tone-mapped with the SAME exposure (the reference's), so the metrics
measure what a viewer sees side by side: ΔE00 on the encoded sRGB display values (through
CIELAB) and PSNR on the display values in [0, 1] (peak 1), both over the object's pixels.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from slicejax.render.color import delta_e2000, srgb_to_lab
from slicejax.render.shading import Rendering, auto_exposure, tonemap

__all__ = ["Comparison", "compare", "psnr"]


class Comparison(NamedTuple):
    """Display images and scores of a rendering against a reference.

    Attributes:
        reference, test: (H, W, 3) display images (encoded sRGB in [0, 1]).
        difference: (H, W, 3) |test - reference| times ``scale``, clipped to [0, 1].
        delta_e: (H, W) ΔE00 per pixel (0 off the object).
        delta_e_mean: mean ΔE00 over the object's pixels.
        delta_e_p95: 95th percentile of ΔE00 over them.
        psnr_db: PSNR of the display values over them, dB (inf if identical).
        scale: the difference image's gain.
        exposure: the shared exposure.
    """

    reference: Float[Array, "H W 3"]
    test: Float[Array, "H W 3"]
    difference: Float[Array, "H W 3"]
    delta_e: Float[Array, "H W"]
    delta_e_mean: Float[Array, ""]
    delta_e_p95: Float[Array, ""]
    psnr_db: Float[Array, ""]
    scale: Float[Array, ""]
    exposure: Float[Array, ""]


def psnr(a: Float[Array, "... 3"], b: Float[Array, "... 3"], mask=None) -> Float[Array, ""]:
    """Peak signal-to-noise ratio in dB of display values in [0, 1] (peak 1) over the
    pixels of ``mask`` (all if None)."""
    se = jnp.sum((a - b) ** 2, axis=-1)
    if mask is None:
        mse = jnp.mean(se) / 3.0
    else:
        mse = jnp.sum(jnp.where(mask, se, 0.0)) / jnp.maximum(3.0 * jnp.sum(mask), 1.0)
    return jnp.where(mse > 0, -10.0 * jnp.log10(jnp.where(mse > 0, mse, 1.0)), jnp.inf)


@jax.jit
def _compare(ref: Rendering, test: Rendering, exposure, scale):
    mask = ref.mask & test.mask
    a = tonemap(ref.radiance, exposure, mask=ref.mask)
    b = tonemap(test.radiance, exposure, mask=test.mask)
    de = jnp.where(mask, delta_e2000(srgb_to_lab(a), srgb_to_lab(b)), 0.0)
    n = jnp.maximum(jnp.sum(mask), 1)
    de_mean = jnp.sum(de) / n
    de_p95 = jnp.nanpercentile(jnp.where(mask, de, jnp.nan), 95.0)
    diff = jnp.clip(jnp.abs(b - a) * scale, 0.0, 1.0)
    return Comparison(a, b, diff, de, de_mean, de_p95, psnr(a, b, mask), jnp.asarray(scale, a.dtype),
                      jnp.asarray(exposure, a.dtype))


def compare(ref: Rendering, test: Rendering, exposure=None, scale: float = 8.0) -> Comparison:
    """Tone-map both renderings with one exposure and score ``test`` against ``ref``.

    Args:
        ref, test: renderings of the same scene (same size and object).
        exposure: shared exposure; default :func:`auto_exposure` of the reference.
        scale: gain of the difference image (differences of 1/scale show as full white).
    """
    if ref.radiance.shape != test.radiance.shape:
        raise ValueError(f"renderings differ in shape: {ref.radiance.shape} vs {test.radiance.shape}")
    if exposure is None:
        exposure = auto_exposure(ref)
    return _compare(ref, test, jnp.asarray(exposure), jnp.asarray(scale))
