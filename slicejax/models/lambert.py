"""Lambertian BRDF, f = kd/π: the reference whose albedo is exactly kd."""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from slicejax.brdf import BRDF, local_vectors

from .kurt import _as_float
from .schema import UNIT, Param, Schema, register


class Lambert(BRDF):
    """Ideal diffuse reflector.

    Attributes:
        kd: albedo per RGB channel, shape (3,); the value is kd/π in 1/sr.
        gamma: orientation in radians, shape (); kept for a uniform interface (every
            model has one), it has no effect because the model is isotropic.
    """

    SCHEMA: ClassVar[Schema] = Schema({"kd": Param(UNIT)}, fit=False)
    """One albedo; the diffuse reference, not offered by `slicejax.fit`."""

    kd: Float[Array, "3"] = eqx.field(converter=_as_float)
    gamma: Float[Array, ""] = eqx.field(converter=_as_float, default=0.0)

    def __call__(self, dirs: Float[Array, "4"]) -> Float[Array, "3"]:
        """RGB value in 1/sr at `dirs = [θi, φi, θv, φv]` (radians); 0 below the horizon."""
        wi, wv = local_vectors(dirs, self.gamma)
        above = (wi[2] > 0) & (wv[2] > 0)
        return jnp.where(above, self.kd / jnp.pi, 0.0)


register("lambert", Lambert)
