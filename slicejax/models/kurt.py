"""Kurt, Szirmay-Kalos & Křivánek 2010 anisotropic BRDF, and the microfacet geometry it
shares with the Ward family (`ward.py` imports `half_vector_geometry` from here).

    f(ωi, ωv) = kd/π + Σ_l ks_l F_l(ωi·h) D_l(h) / (4 (ωi·h) [(n·ωi)(n·ωv)]^α_l)

with an anisotropic Beckmann D normalised so that ∫ D(h) (h·n) dω_h = 1 and Schlick's
Fresnel F(u) = F0 + (1 − F0)(1 − u)⁵ (see docs/models.md).
"""

from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from slicejax._jit import device_array
from slicejax.brdf import BRDF, local_vectors

from .schema import UNIT, WIDTH, Interval, Param, Schema, register

COS_EPS = 1e-6
"""Floor for cosines (and so for H_z/2) in denominators.

Every model here divides by a power of n·ωi, n·ωv or h·n, all of which reach 0 at
grazing angles. Clamping at 1e-6 keeps values and gradients finite up to θ = 90°
while changing nothing for θ below 90° − 6e-5°, i.e. for every direction a gonioreflectometer
can reach. It suits float32 too: the models evaluate each lobe as exp(sum of logs), so a
derivative is the value times derivatives of logs (1/cos ≤ 1e6, 1/H_z ≤ 5e5, and the
exponent's), never a reciprocal of a power of H_z small enough to underflow. Measured
limit in float32: finite for every α ≤ 0.5 (BRDF Explorer's range, the whole library);
with α up to 1, the value near forward grazing (both θ within 1e-4° of 90°, opposite
azimuths) reaches ~1e18 and its derivatives overflow float32; use float64 there.
"""


def _as_float(x) -> Array:
    """Converter for model fields: a floating jnp array (default float precision), so
    every parameter is a differentiable PyTree leaf even when given as int or list.

    Fields have the same (strong) dtype whether built from floats or arrays, so models stack
    and vmap consistently."""
    if not isinstance(x, jax.core.Tracer):  # a host value: converted without a device kernel
        a = np.asarray(x)
        return device_array(a if np.issubdtype(a.dtype, np.inexact) else a.astype(np.float64))
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.inexact):
        return x.astype(jax.dtypes.canonicalize_dtype(jnp.float64))
    return jnp.asarray(x, dtype=x.dtype)  # an explicit dtype drops a weak type


class HalfVectorGeometry(NamedTuple):
    """Grazing-safe quantities of one direction pair (all dimensionless).

    Attributes:
        above: both directions strictly above the horizon (n·ω > 0).
        cos_i: n·ωi clamped below at `COS_EPS`.
        cos_v: n·ωv clamped below at `COS_EPS`.
        H: the unnormalised half vector ωi + ωv (local frame).
        hz: H·n computed from the clamped cosines (≥ 2·COS_EPS).
        hh: |H|², floored at hz². This is an identity wherever the cosines are not
            clamped (|H|² ≥ H_z²); it bites only below the horizon or within 6e-5° of it,
            e.g. for ωv ≈ −ωi, where it keeps sqrt(hh) and log(hh) finite.
    """

    above: Bool[Array, ""]
    cos_i: Float[Array, ""]
    cos_v: Float[Array, ""]
    H: Float[Array, "3"]
    hz: Float[Array, ""]
    hh: Float[Array, ""]


def half_vector_geometry(wi: Float[Array, "3"], wv: Float[Array, "3"]) -> HalfVectorGeometry:
    """Grazing-safe half-vector geometry of unit light/view vectors in the local frame.

    Args:
        wi: light direction, unit vector pointing away from the surface.
        wv: view direction, unit vector pointing away from the surface.

    Returns:
        The clamped cosines, H = ωi + ωv and its safe z component and squared length.
    """
    above = (wi[2] > 0) & (wv[2] > 0)
    cos_i = jnp.maximum(wi[2], COS_EPS)
    cos_v = jnp.maximum(wv[2], COS_EPS)
    H = wi + wv
    hz = cos_i + cos_v
    hh = jnp.maximum(jnp.dot(H, H), hz * hz)
    return HalfVectorGeometry(above, cos_i, cos_v, H, hz, hh)


def beckmann_exponent(H: Float[Array, "3"], hz, mx, my):
    """((H_x/m_x)² + (H_y/m_y)²) / H_z²: scale-free, so H need not be normalised.

    Args:
        H: half vector (any positive length), local frame.
        hz: its z component (kept separate so callers can pass a clamped value).
        mx: roughness (RMS slope) along the tangent x; broadcasts with `my`.
        my: roughness along the bitangent y.
    """
    return ((H[0] / mx) ** 2 + (H[1] / my) ** 2) / (hz * hz)


def beckmann_d(h: Float[Array, "3"], mx, my):
    """Anisotropic Beckmann distribution D(h) in 1/sr for a UNIT half vector h with
    h_z > 0, normalised so that ∫ D(h) (h·n) dω_h = 1 over the hemisphere.

    Args:
        h: unit half vector, local frame.
        mx: roughness along x (broadcasts with `my`, e.g. shape (L, 3)).
        my: roughness along y.

    Returns:
        D(h), shape of `mx * my`.
    """
    hz = h[2]
    return jnp.exp(-beckmann_exponent(h, hz, mx, my)) / (jnp.pi * mx * my * hz**4)


class Kurt(BRDF):
    """Kurt et al. 2010 BRDF: a diffuse term plus L anisotropic Beckmann lobes.

    All parameters are per RGB channel (the seed fits each channel separately).

    Attributes:
        kd: diffuse albedo, shape (3,); contributes kd/π.
        ks: lobe weights, shape (L, 3).
        F0: Schlick reflectance at normal incidence, shape (L, 3).
        mx: Beckmann roughness along the anisotropy axis, shape (L, 3), > 0.
        my: Beckmann roughness across it, shape (L, 3), > 0.
        alpha: exponent of (n·ωi)(n·ωv) in the denominator, shape (L, 3).
        gamma: orientation of the anisotropy axis from x, radians, shape ().
    """

    SCHEMA: ClassVar[Schema] = Schema(
        {
            "kd": Param(UNIT),
            # ks multiplies F0 ≤ 1: dielectric lobes need ks ≫ 1
            "ks": Param(Interval(0.0, 10.0), ("log", 0.05, 3.0), 0.5, lobe=True, weight=True),
            "F0": Param(UNIT, ("lin", 0.05, 0.95), 0.5, lobe=True),
            "mx": Param(WIDTH, ("log", 0.02, 0.6), 0.15, lobe=True, shape=True),
            "my": Param(WIDTH, ("log", 0.02, 0.6), 0.15, lobe=True, shape=True),
            # BRDF Explorer's slider stops at 0.5 (Ward's sqrt); 1 is Dür's cosθi·cosθv form, so
            # [0, 1] spans both published normalisations and leaves a fit room to choose.
            "alpha": Param(Interval(0.0, 1.0), ("lin", 0.05, 0.95), 0.5, lobe=True, shape=True),
        },
        axes=("mx", "my"),
    )
    """Parameters (`slicejax.models.schema`); start ranges are where real materials sit."""

    kd: Float[Array, "3"] = eqx.field(converter=_as_float)
    ks: Float[Array, "L 3"] = eqx.field(converter=_as_float)
    F0: Float[Array, "L 3"] = eqx.field(converter=_as_float)
    mx: Float[Array, "L 3"] = eqx.field(converter=_as_float)
    my: Float[Array, "L 3"] = eqx.field(converter=_as_float)
    alpha: Float[Array, "L 3"] = eqx.field(converter=_as_float)
    gamma: Float[Array, ""] = eqx.field(converter=_as_float, default=0.0)

    def __call__(self, dirs: Float[Array, "4"]) -> Float[Array, "3"]:
        """RGB value in 1/sr (no cosine factor) at `dirs = [θi, φi, θv, φv]` (radians)."""
        wi, wv = local_vectors(dirs, self.gamma)
        g = half_vector_geometry(wi, wv)
        h_len = jnp.sqrt(g.hh)
        # With the unnormalised H: 1/h_z⁴ = (|H|²/H_z²)², and ωi·h = |H|/2 exactly for unit
        # ωi, ωv, so 4(ωi·h) = 2|H|. The lobe is exp(sum of logs of D and the denominator):
        # its derivative is then value × (derivative of the logs), finite wherever the value
        # is, whereas a quotient by H_z⁴ ~ 1e-23 puts H_z⁸ into the derivative, which
        # underflows float32 at grazing angles and gives inf/NaN gradients.
        log_lobe = (
            -beckmann_exponent(g.H, g.hz, self.mx, self.my)
            + 2.0 * jnp.log(g.hh / (g.hz * g.hz))
            - jnp.log(jnp.pi * self.mx * self.my)
            - jnp.log(2.0 * h_len)
            - self.alpha * (jnp.log(g.cos_i) + jnp.log(g.cos_v))
        )
        u = 0.5 * h_len
        fresnel = self.F0 + (1.0 - self.F0) * (1.0 - u) ** 5
        spec = self.ks * fresnel * jnp.exp(log_lobe)
        f = self.kd / jnp.pi + jnp.sum(spec, axis=-2)
        return jnp.where(g.above, f, 0.0)


register("kurt", Kurt)
