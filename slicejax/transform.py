"""Value transforms: the domain in which the sampler compares values and the reconstruction
interpolates them (pure JAX; docs/reconstruction.md, "Value transform").

A BRDF spans many decades between its highlight and its dark flanks, and the paper's error
is relative. Interpolating log(f + d) instead of f makes an interpolation error a relative
one, so the sampler's leave-one-out weights look for relative structure and the
reconstruction does not carry peak values into the dark flanks. The offset d keeps the log
finite at zero and decides how far down the relative treatment reaches: d = rel x (the
channel's largest value among the slice intersections), so it is fixed by the first batch
of an acquisition, which a hardware run and its replay both have before any decision.

``kind = "none"`` is the identity (the paper's method): every function below then returns
its input untouched, so results are bit-for-bit those of the untransformed code.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from slicejax.defaults import DEFAULT_TRANSFORM_REL, TRANSFORMS

__all__ = ["TRANSFORMS", "TransformSpec", "ValueTransform", "offset_from", "identity"]

# Offset floor where a channel's intersections are all zero (a black channel): log stays finite.
_TINY = 1e-12


@dataclass(frozen=True)
class TransformSpec:
    """What to apply: ``kind`` ("none" | "log") and, for "log", ``rel`` (the offset as a
    fraction of each channel's largest intersection value). Hashable: it is static
    configuration of the sampler and of the reconstruction."""

    kind: str = "none"
    rel: float = DEFAULT_TRANSFORM_REL

    def __post_init__(self):
        if self.kind not in TRANSFORMS:
            raise ValueError(f"value transform {self.kind!r} is not one of {', '.join(TRANSFORMS)}")
        if not (np.isfinite(self.rel) and 0.0 < self.rel <= 1e3):
            raise ValueError(f"transform offset rel = {self.rel!r} must be a finite number in (0, 1000]")

    def to_dict(self) -> dict:
        return {"kind": self.kind, "rel": float(self.rel)}

    @classmethod
    def from_dict(cls, d) -> "TransformSpec":
        return cls(str(d.get("kind", "none")), float(d.get("rel", DEFAULT_TRANSFORM_REL)))


def offset_from(values: Float[Array, "U 3"], mask: Bool[Array, " U"], rel: float) -> Float[Array, "3"]:
    """rel x the per-channel maximum of ``values`` over ``mask``; a channel whose maximum is
    not positive takes the largest channel's, and an all-zero batch a tiny floor."""
    v = jnp.where(mask[:, None], jnp.nan_to_num(values, nan=0.0, posinf=0.0, neginf=0.0), 0.0)
    top = jnp.max(v, axis=0)
    top = jnp.where(top > 0, top, jnp.max(top))
    return jnp.maximum(rel * top, _TINY).astype(values.dtype)


class ValueTransform(eqx.Module):
    """A transform with its offset fixed (per channel, (3,)). Forward maps values (..., 3);
    inverse maps interpolated values whose last axis is a multiple of 3 with the channel
    innermost (the layouts of the reconstruction kernels)."""

    offset: Float[Array, "3"]
    kind: str = eqx.field(static=True, default="none")

    def forward(self, v):
        if self.kind == "none":
            return v
        return jnp.log(jnp.maximum(v, 0.0) + self.offset.astype(v.dtype))

    def inverse(self, r):
        if self.kind == "none":
            return r
        d = jnp.tile(self.offset.astype(r.dtype), r.shape[-1] // 3)
        return jnp.maximum(jnp.exp(r) - d, 0.0)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "offset": [float(x) for x in np.asarray(self.offset)]}


def identity() -> ValueTransform:
    return ValueTransform(jnp.zeros(3, jnp.float32), "none")
