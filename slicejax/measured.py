"""Measured BRDFs of the RGL material database (Dupuy & Jakob 2018), evaluated in JAX.

The RGL `.bsdf` files store a BRDF in the "adaptive parameterization" of Dupuy & Jakob,
"An Adaptive Parameterization for Efficient Material Acquisition and Rendering" (SIGGRAPH
Asia 2018). This module is a transcription of the evaluation in Mitsuba 3
(`src/bsdfs/measured.cpp` with the `Marginal2D<Float, D, true>` warps of
`include/mitsuba/core/distr_2d.h`, version 3.9.1) and of rgl-epfl `brdf-loader`
(`powitacq_rgb.inl`), written for ONE direction pair so that `jax.vmap` batches it:

1. Both directions are mapped to the local frame; for anisotropic files whose `phi_i` grid
   covers only half or a quarter of the circle ("reduction" 2 or 4) both are mirrored so
   that the light lies in the tabulated range, as Mitsuba does.
2. Light `ωi` and half vector `h` go to the unit square with `u_θ = sqrt(2θ/π)`,
   `u_φ = (φ + π)/(2π)`; for isotropic files `φh` is taken relative to `φi`.
3. The VNDF warp (a piecewise-bilinear marginal/conditional 2D distribution whose tables
   are linearly interpolated over the `phi_i`/`theta_i` grids) is inverted at `u(h)`,
   giving a position in the sample square.
4. `f_c = rgb(sample | φi, θi, c) · ndf(u(h)) / (4 · sigma(u(ωi)))` (the last factor only
   when the file's `jacobian` flag is set), negatives clamped to 0. The negatives come
   from out-of-gamut spectral-to-RGB conversions; `powitacq_rgb` clamps them, Mitsuba's
   `eval` returns them as they are.

The `luminance` field serves importance sampling only, and Mitsuba does not read `valid`
either; neither is read here.

Mitsuba's `eval` returns this value as the BSDF times the foreshortening `cos θv` of the
second direction (the tables store `f · cos θo`); the module divides it out and returns
the BRDF itself, in 1/sr, with the light `ωi = (θi, φi)` being the direction whose angles
parameterise the tables (Mitsuba's `si.wi`) and `ωv` the one foreshortened (Mitsuba's
`wo`). `tests/test_measured.py` checks both choices against Mitsuba and reciprocity.

This module is pure: arrays in, arrays out. Reading files is `slicejax.io.bsdf`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from slicejax.brdf import BRDF, local_vectors

__all__ = ["RGLMeasured"]


class RGLMeasured(BRDF):
    """A measured RGL BRDF (RGB version), isotropic or anisotropic.

    Build it with `RGLMeasured.from_tables` (from the arrays of a `.bsdf` file) or with
    `slicejax.io.bsdf.load_bsdf(path)`. Angles in the tables are in radians; with
    `P = len(phi_i)`, `T = len(theta_i)`:

    Attributes:
        theta_i: elevations of the light where the tables are given, (T,), radians,
            increasing from 0 to π/2.
        phi_i: azimuths of the light where the tables are given, (P,), radians; a single
            entry (0) for isotropic files.
        ndf: microfacet normal distribution on the unit square of `h`, (ny, nx), row = u_φ,
            column = u_θ, in the file's units (used as a ratio with `sigma`).
        sigma: projected microfacet area on the unit square of `ωi`, (ny, nx), same layout.
        vndf_tables: per (φi, θi) slice, the normalised VNDF density and its conditional
            CDF with a leading zero column, (P, T, 2, H, W); row = u_φ(h), column = u_θ(h).
        vndf_rows: per slice, the conditional CDF's row totals and the marginal CDF with a
            leading zero, (P, T, 2, H).
        rgb: per slice, the RGB tables over the sample square, (P, T, 3, N, N).
        gamma: orientation of the material's tangent (the tables' φ = 0) from x,
            radians, shape (); Mitsuba has no such rotation, and 0 reproduces it.
        isotropic: the file holds at most two `phi_i` entries (Mitsuba's rule); then the
            half vector's azimuth is taken relative to the light's.
        jacobian: the file's `jacobian` flag; when set, values are multiplied by
            `ndf / (4 sigma)`.
        reduction: 1, 2 or 4 for anisotropic files whose `phi_i` grid spans 2π, π or π/2
            (mirror symmetry); 0 for isotropic files.
    """

    theta_i: Float[Array, " T"]
    phi_i: Float[Array, " P"]
    ndf: Float[Array, "ny nx"]
    sigma: Float[Array, "ny nx"]
    vndf_tables: Float[Array, "P T 2 H W"]
    vndf_rows: Float[Array, "P T 2 H"]
    rgb: Float[Array, "P T 3 N N"]
    gamma: Float[Array, ""]
    isotropic: bool = eqx.field(static=True)
    jacobian: bool = eqx.field(static=True)
    reduction: int = eqx.field(static=True)

    @classmethod
    def from_tables(
        cls,
        tables: Mapping[str, ArrayLike],
        gamma: float = 0.0,
    ) -> RGLMeasured:
        """Build the evaluator from the arrays of a `.bsdf` file.

        The VNDF's conditional and marginal CDFs are built here, on the host in float64,
        the way Mitsuba's `Marginal2D(normalize=true, enable_sampling=true)` with
        continuous (bilinear) patches builds them; `ndf`, `sigma` and `rgb` are used
        unnormalised, as Mitsuba does.

        Args:
            tables: arrays by field name: `theta_i` (T,), `phi_i` (P,), `ndf` (ny, nx),
                `sigma` (ny, nx), `vndf` (P, T, H, W), `rgb` (P, T, 3, N, M) and
                `jacobian` (1,); angles in radians. Other fields are ignored.
            gamma: orientation of the material's tangent from x, radians.

        Returns:
            The evaluator; its arrays have JAX's default float precision.

        Raises:
            ValueError: a field is missing or the shapes are inconsistent; the message
                names the field and the expected shape.
        """
        arr = _check_tables(tables)
        vndf = arr["vndf"]
        _, _, h, w = vndf.shape

        # Mitsuba's Marginal2D<.., Continuous=true>: the density is bilinear on each patch,
        # so a row's CDF accumulates trapezoids along x, and the marginal over rows
        # accumulates trapezoids of the row totals along y; both end at 1 after `norm`.
        cond = np.cumsum((0.5 / (w - 1)) * (vndf[..., :-1] + vndf[..., 1:]), axis=-1)
        row_total = cond[..., -1]
        marg = np.cumsum((0.5 / (h - 1)) * (row_total[..., :-1] + row_total[..., 1:]), axis=-1)
        with np.errstate(divide="ignore"):
            norm = 1.0 / marg[..., -1]
        norm = np.where(np.isfinite(norm), norm, 0.0)  # an all-zero slice stays zero
        data = vndf * norm[..., None, None]
        cond = cond * norm[..., None, None]
        marg = marg * norm[..., None]
        # A leading zero turns Mitsuba's masked gathers at index -1 into plain lookups.
        cond0 = np.concatenate([np.zeros_like(cond[..., :1]), cond], axis=-1)
        marg0 = np.concatenate([np.zeros_like(marg[..., :1]), marg], axis=-1)
        # Stacked so that one gather per point fetches every corner the inversion needs.
        vndf_tables = np.stack([data, cond0], axis=2)
        vndf_rows = np.stack([cond[..., -1], marg0], axis=2)

        phi_i = arr["phi_i"]
        isotropic = phi_i.shape[0] <= 2
        reduction = 0
        if not isotropic:
            reduction = int(np.rint(2 * np.pi / (phi_i[-1] - phi_i[0])))

        def f(x: np.ndarray) -> Array:
            return jnp.asarray(x, dtype=jax.dtypes.canonicalize_dtype(jnp.float64))

        return cls(
            theta_i=f(arr["theta_i"]),
            phi_i=f(phi_i),
            ndf=f(arr["ndf"]),
            sigma=f(arr["sigma"]),
            vndf_tables=f(vndf_tables),
            vndf_rows=f(vndf_rows),
            rgb=f(arr["rgb"]),
            gamma=f(gamma),
            isotropic=bool(isotropic),
            jacobian=bool(arr["jacobian"].reshape(-1)[0]),
            reduction=reduction,
        )

    def __call__(self, dirs: Float[Array, "4"]) -> Float[Array, "3"]:
        """RGB BRDF value in 1/sr (no cosine factor) at `dirs = [θi, φi, θv, φv]` (radians).

        Zero when either direction is at or below the horizon, and where the tabulated
        RGB is negative (out-of-gamut conversions of the spectral data).
        """
        wi, wo = local_vectors(dirs, self.gamma)
        cos_o = wo[2]
        active = (wi[2] > 0) & (cos_o > 0)

        if self.reduction >= 2:
            # Mitsuba mirrors both directions so that the light lands where phi_i is
            # tabulated: y <= 0 (reduction 2), and also x <= 0 (reduction 4).
            sy = wi[1]
            sx = wi[0] if self.reduction == 4 else sy
            wi = jnp.stack([_mulsign_neg(wi[0], sx), _mulsign_neg(wi[1], sy), wi[2]])
            wo = jnp.stack([_mulsign_neg(wo[0], sx), _mulsign_neg(wo[1], sy), wo[2]])

        m = wi + wo
        m = m / jnp.sqrt(jnp.sum(m * m))
        theta_i, phi_i = _elevation(wi), jnp.arctan2(wi[1], wi[0])
        theta_m, phi_m = _elevation(m), jnp.arctan2(m[1], m[0])

        u_wi = jnp.stack([_theta2u(theta_i), _phi2u(phi_i)])
        u_m_phi = _phi2u(phi_m - phi_i if self.isotropic else phi_m)
        u_m = jnp.stack([_theta2u(theta_m), u_m_phi - jnp.floor(u_m_phi)])

        weights = self._param_weights(phi_i, theta_i)
        sample = self._invert_vndf(u_m, weights)
        rgb = self._eval_rgb(sample, weights)
        if self.jacobian:
            rgb = rgb * (_eval_bilinear(self.ndf, u_m) / (4.0 * _eval_bilinear(self.sigma, u_wi)))

        value = jnp.maximum(rgb, 0.0) / jnp.where(active, cos_o, 1.0)
        return jnp.where(active, value, 0.0)

    # -- pieces of the evaluation ---------------------------------------------------------

    def _param_weights(self, phi_i: Array, theta_i: Array) -> _ParamWeights:
        """Slice indices and linear weights of the light's (φi, θi) on the table grids."""
        it, wt = _interval_weights(self.theta_i, theta_i)
        if self.phi_i.shape[0] > 1:
            ip, wp = _interval_weights(self.phi_i, phi_i)
        else:
            # A single slice: Mitsuba uses weights (1, 0) and stride 0.
            ip, wp = jnp.zeros((), dtype=it.dtype), jnp.zeros_like(wt)
        return _ParamWeights(ip, wp, it, wt)

    def _lookup(self, table: Array, w: _ParamWeights, start: tuple, size: tuple) -> Array:
        """Block `table[φ-slice, θ-slice, start : start + size]`, interpolated over the
        (φi, θi) grid cell: one gather per call."""
        n_phi = 2 if table.shape[0] > 1 else 1
        starts = [jnp.asarray(i, dtype=jnp.int32) for i in (w.ip, w.it, *start)]
        block = jax.lax.dynamic_slice(table, starts, (n_phi, 2, *size))
        block = block[:, 0] * (1.0 - w.wt) + block[:, 1] * w.wt
        if n_phi == 2:
            return block[0] * (1.0 - w.wp) + block[1] * w.wp
        return block[0]

    def _invert_vndf(self, u_m: Array, w: _ParamWeights) -> Array:
        """Mitsuba's `Marginal2D<Float, 2, true>::invert_continuous`: position in the
        sample square whose image under the VNDF warp is `u_m` = (u_θ, u_φ) of `h`."""
        h, wdt = self.vndf_tables.shape[-2:]
        inv_patch = jnp.array([wdt - 1, h - 1], dtype=u_m.dtype)
        s = jnp.clip(u_m, 0.0, 1.0) * inv_patch
        pos = jnp.minimum(s.astype(jnp.int32), jnp.array([wdt - 2, h - 2], dtype=jnp.int32))
        fx, fy = s[0] - pos[0], s[1] - pos[1]

        block = self._lookup(self.vndf_tables, w, (0, pos[1], pos[0]), (2, 2, 2))
        (v00, v10), (v01, v11) = block[0, 0], block[0, 1]
        cdf0, cdf1 = block[1, 0, 0], block[1, 1, 0]
        rows = self._lookup(self.vndf_rows, w, (0, pos[1]), (2, 2))
        r0, r1, marg = rows[0, 0], rows[0, 1], rows[1, 0]

        # Invert the conditional along x (u_θ), then the marginal along y (u_φ).
        c0, c1 = _lerp(v00, v01, fy), _lerp(v10, v11, fy)
        x = fx * _lerp(c0, c1, 0.5 * fx) / (wdt - 1) + _lerp(cdf0, cdf1, fy)
        row = _lerp(r0, r1, fy)
        # Mitsuba divides unguarded (NaN on an all-zero row); 0 keeps a batch finite.
        x = jnp.where(row != 0, x / jnp.where(row != 0, row, 1.0), 0.0)
        y = fy * _lerp(r0, r1, 0.5 * fy) / (h - 1) + marg
        return jnp.stack([x, y])

    def _eval_rgb(self, sample: Array, w: _ParamWeights) -> Array:
        """Bilinear lookup of the RGB tables at `sample`, interpolated over (φi, θi)."""
        n_y, n_x = self.rgb.shape[-2:]
        pos, frac = _patch(sample, n_x, n_y)
        block = self._lookup(self.rgb, w, (0, pos[1], pos[0]), (3, 2, 2))
        return _bilinear(block[:, 0, 0], block[:, 0, 1], block[:, 1, 0], block[:, 1, 1], frac)


class _ParamWeights(NamedTuple):
    """Lower grid indices and upper weights of the light's azimuth and elevation."""

    ip: Array
    wp: Array
    it: Array
    wt: Array


def _interval_weights(grid: Array, x: Array) -> tuple[Array, Array]:
    """Mitsuba's `interpolate_weights` for one parameter: the index `i` of the grid
    interval holding `x` (clamped to [0, n−2]; `find_interval` with `grid[k] < x`) and the
    weight of `grid[i+1]`, clamped to [0, 1]."""
    n = grid.shape[0]
    # A compare-all count beats a bisection for the short (≤ ~20 entry) parameter grids.
    i = jnp.clip(jnp.sum(grid < x), 1, n - 1).astype(jnp.int32) - 1
    p0, p1 = grid[i], grid[i + 1]
    return i, jnp.clip((x - p0) / (p1 - p0), 0.0, 1.0)


def _patch(pos: Array, n_x: int, n_y: int) -> tuple[Array, Array]:
    """Bilinear patch (lower corner index, fraction in it) of a point of the unit square on
    an `n_x` × `n_y` node grid, as Mitsuba's `Marginal2D::eval` finds it."""
    inv_patch = jnp.array([n_x - 1, n_y - 1], dtype=pos.dtype)
    p = jnp.clip(pos, 0.0, 1.0) * inv_patch
    idx = jnp.minimum(p.astype(jnp.int32), jnp.array([n_x - 2, n_y - 2], dtype=jnp.int32))
    return idx, p - idx


def _eval_bilinear(table: Array, pos: Array) -> Array:
    """`Marginal2D<Float, 0>::eval` without normalisation: bilinear value of a (ny, nx)
    table at `pos` = (x, y) in the unit square."""
    n_y, n_x = table.shape
    idx, frac = _patch(pos, n_x, n_y)
    block = jax.lax.dynamic_slice(table, (idx[1], idx[0]), (2, 2))
    return _bilinear(block[0, 0], block[0, 1], block[1, 0], block[1, 1], frac)


def _bilinear(v00: Array, v10: Array, v01: Array, v11: Array, frac: Array) -> Array:
    """`warp::square_to_bilinear_pdf`: v_xy at the corners, `frac` = (x, y) in [0, 1]²."""
    return _lerp(_lerp(v00, v10, frac[0]), _lerp(v01, v11, frac[0]), frac[1])


def _lerp(a: Array, b: Array, t: Array) -> Array:
    return a + (b - a) * t


def _elevation(d: Array) -> Array:
    """θ of a unit vector, radians; Mitsuba's stable form of `acos(d.z)` near the pole."""
    dist = jnp.sqrt(d[0] ** 2 + d[1] ** 2 + (d[2] - 1.0) ** 2)
    return 2.0 * jnp.arcsin(jnp.clip(0.5 * dist, -1.0, 1.0))


def _theta2u(theta: Array) -> Array:
    return jnp.sqrt(theta * (2.0 / jnp.pi))


def _phi2u(phi: Array) -> Array:
    return (phi + jnp.pi) * (0.5 / jnp.pi)


def _mulsign_neg(v: Array, s: Array) -> Array:
    """drjit's `mulsign_neg`: `v` if the sign bit of `s` is set, else `−v` (so +0 flips)."""
    return jnp.where(jnp.signbit(s), v, -v)


_REQUIRED = ("theta_i", "phi_i", "ndf", "sigma", "vndf", "rgb", "jacobian")


def _check_tables(tables: Mapping[str, ArrayLike]) -> dict[str, np.ndarray]:
    """The fields `from_tables` uses, as float64 arrays (jacobian as given), after the
    shape checks of Mitsuba's `measured` plugin that this evaluator relies on."""
    missing = [k for k in _REQUIRED if k not in tables]
    if missing:
        raise ValueError(f"missing field(s) {', '.join(missing)}; expected {', '.join(_REQUIRED)}")
    arr = {k: np.asarray(tables[k]) for k in _REQUIRED}
    for k in _REQUIRED[:-1]:
        arr[k] = arr[k].astype(np.float64)
    theta_i, phi_i = arr["theta_i"], arr["phi_i"]

    def expect(name: str, ok: bool, what: str) -> None:
        if not ok:
            raise ValueError(f"field '{name}' has shape {arr[name].shape}; expected {what}")

    expect("theta_i", theta_i.ndim == 1 and theta_i.shape[0] >= 2, "(T,) with T >= 2")
    expect("theta_i", bool(np.all(np.diff(theta_i) > 0)), "strictly increasing values")
    expect("phi_i", phi_i.ndim == 1 and phi_i.shape[0] >= 1, "(P,) with P >= 1")
    expect("phi_i", bool(np.all(np.diff(phi_i) > 0)), "strictly increasing values")
    n_phi, n_theta = phi_i.shape[0], theta_i.shape[0]
    for k in ("ndf", "sigma"):
        expect(k, arr[k].ndim == 2 and min(arr[k].shape) >= 2, "(ny, nx) with ny, nx >= 2")
    vndf, rgb = arr["vndf"], arr["rgb"]
    expect(
        "vndf",
        vndf.ndim == 4 and vndf.shape[:2] == (n_phi, n_theta) and min(vndf.shape[2:]) >= 2,
        f"({n_phi}, {n_theta}, H, W) with H, W >= 2 (len(phi_i), len(theta_i), ...)",
    )
    expect(
        "rgb",
        rgb.ndim == 5 and rgb.shape[:3] == (n_phi, n_theta, 3) and min(rgb.shape[3:]) >= 2,
        f"({n_phi}, {n_theta}, 3, N, N) with N >= 2",
    )
    expect("jacobian", arr["jacobian"].size == 1, "(1,)")
    if n_phi > 2:
        span = phi_i[-1] - phi_i[0]
        reduction = int(np.rint(2 * np.pi / span))
        if reduction not in (1, 2, 4):
            raise ValueError(
                f"field 'phi_i' spans {span:.4f} rad; expected 2π, π or π/2 "
                "(anisotropic reduction 1, 2 or 4)"
            )
    return arr
