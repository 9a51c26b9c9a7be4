"""A dense tabulated BRDF (the BRDF.h5 layout) as a jittable BRDF: multilinear lookup.

The table holds values on the regular grid theta_i, theta_v in {0, s_t, ..., theta_max}
and phi_i, phi_v in {0, s_p, ..., 360 - s_p} (degrees), laid out [theta_i, theta_v, phi_i,
phi_v, channel] (:mod:`slicejax.grid`). Lookup is linear in each of the four angles (16
corners); phi is periodic, theta is clamped to [0, theta_max], so directions beyond the
table's last elevation (a sphere's silhouette, grazing lights) take the value at
theta_max: the table says nothing about them.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from slicejax.brdf import BRDF
from slicejax.grid import Grid

__all__ = ["GridBRDF", "grid_brdf"]


class GridBRDF(BRDF):
    """Multilinear interpolation of a BRDF table.

    Attributes:
        table: (G, G, P, P, 3) values in 1/sr on the grid.
        theta_step, phi_step: grid steps in degrees.
    """

    table: Float[Array, "G G P P 3"]
    theta_step: float = eqx.field(static=True)
    phi_step: float = eqx.field(static=True)

    def __call__(self, dirs: Float[Array, "4"]) -> Float[Array, "3"]:
        """RGB value in 1/sr at one direction pair [theta_i, phi_i, theta_v, phi_v] in
        radians."""
        G, P = self.table.shape[0], self.table.shape[2]
        d = jnp.rad2deg(dirs)
        ti = jnp.clip(d[0] / self.theta_step, 0.0, G - 1.0)
        tv = jnp.clip(d[2] / self.theta_step, 0.0, G - 1.0)
        pi = jnp.mod(d[1], 360.0) / self.phi_step
        pv = jnp.mod(d[3], 360.0) / self.phi_step
        # theta: the last cell's left corner is G-2 so theta_max itself interpolates to
        # the last row with weight 1; phi: wrap both corners
        i0 = jnp.minimum(jnp.floor(ti), G - 2).astype(jnp.int32)
        v0 = jnp.minimum(jnp.floor(tv), G - 2).astype(jnp.int32)
        p0 = jnp.floor(pi).astype(jnp.int32)
        q0 = jnp.floor(pv).astype(jnp.int32)
        fi, fv, fp, fq = ti - i0, tv - v0, pi - p0, pv - q0
        out = jnp.zeros(3, self.table.dtype)
        for c in range(16):
            bi, bv, bp, bq = (c >> 3) & 1, (c >> 2) & 1, (c >> 1) & 1, c & 1
            w = ((fi if bi else 1 - fi) * (fv if bv else 1 - fv)
                 * (fp if bp else 1 - fp) * (fq if bq else 1 - fq))
            out = out + w * self.table[i0 + bi, v0 + bv, (p0 + bp) % P, (q0 + bq) % P]
        return out


def grid_brdf(table, grid: Grid) -> GridBRDF:
    """A :class:`GridBRDF` from a table on ``grid`` (e.g. what
    :func:`slicejax.io.runs.read_brdf` returns)."""
    table = jnp.asarray(table)
    if table.shape != grid.shape:
        raise ValueError(f"table shape {table.shape} does not match the grid {grid.shape}")
    if len(grid.theta) < 2:
        raise ValueError("the grid needs at least two elevations")
    return GridBRDF(table, float(grid.theta_step), float(grid.phi_step))
