"""Least-squares fits of the Kurt and Ward families to BRDF samples (pure JAX + Optimistix).

The problem
-----------
Data are N direction pairs `(θi, φi, θv, φv)` in DEGREES with RGB values in 1/sr. The
residual of one sample and channel is

    r = w · ( log(ε_c + f_model) − log(ε_c + f_data) ),     w = sqrt(cos θi · cos θv)

* **Log residuals** make an error of x % cost the same in a 100 1/sr highlight and in a
  0.01 1/sr shadow; for small errors log(f_m/f_d) ≈ (f_m − f_d)/f_d, so the sum of squares
  is the L2 counterpart of the MRE the project scores with (docs/decisions.md decision 5). A plain
  absolute residual lets the few highlight samples decide everything; a plain relative
  one, (f_m − f_d)/f_d, is unbounded when the model overshoots a dark sample by orders of
  magnitude and is not symmetric in over- and undershoot.
* **ε_c = 1e-3 × mean of the channel's data** keeps zeros (clamped measured values, below
  the horizon) finite; values far below ε_c are treated as "dark", where a relative error is
  noise anyway.
* **w = sqrt(cos θi cos θv)**: the squared residual is weighted by cos θi cos θv, the
  foreshortening of the light and of the view, symmetric so that it respects Helmholtz
  reciprocity. Near grazing the models diverge (Ward's 1/sqrt(cos), Kurt's albedo growth)
  and gonioreflectometer data are least reliable, and such samples matter least in a
  rendering; the weight reflects that instead of letting them dominate.

The solver
----------
`optimistix.LevenbergMarquardt` (trust-region LM: damped Gauss–Newton steps). Chosen over
dogleg because these problems are routinely rank-deficient or nearly so: γ is
unidentifiable for an isotropic material, Kurt's ks and F0 trade against each other, two
lobes can collapse onto one. LM's damping regularises (JᵀJ + λI) in exactly those
directions, while dogleg needs the undamped Gauss–Newton step, which does not exist when
JᵀJ is singular; with N·3 ≈ 10⁴ residuals and ≤ ~50 parameters the dense Jacobian is
cheap, so nothing favours a matrix-free method either.
The damped step solves the normal equations (JᵀJ + λI) δ = −Jᵀr by Cholesky
(`lineax.Normal(lineax.Cholesky())`) rather than Optimistix's default QR of [J; √λ I],
which factors an (m + p)-row matrix at every trial step where Cholesky factors a p×p one.
Squaring the condition number is harmless in float64 and softened by the damping, which
keeps the matrix definite.

Parameters
----------
The parameters, their order and their roles (per lobe, shared across channels with
`shared_shape`, start ranges) come from each model's schema (`slicejax.models.schema`).
Every physical parameter x with bounds `[lo, hi]` from `slicejax.models.param_bounds` is
x = lo + (hi − lo) · sigmoid(z) with z unconstrained: smooth, never leaves the range, and
log-like near lo (so roughness 0.01 and 0.1 are equally easy to reach). The orientation γ
(when free) is unconstrained in radians: the models are periodic in it. Reported results
are canonical (`canonical`): Kurt lobes sorted narrowest first, a free γ in [−45°, 45°)
(the models are invariant under γ → γ + 180° and under γ → γ + 90° with the two
roughnesses swapped).

Several seeded starts (drawn from typical ranges of each parameter, the first one a
deterministic "typical material") are solved together under `jax.vmap`, and the lowest loss
wins; with `agree` = K they run K at a time and stop once K of them agree on the best loss.
Results are host-side `FitResult`s; the fitted model is `result.brdf`.

Precision: run in float64 (`jax_enable_x64`) where possible: LM squares the condition
number in its steps' accuracy, and float32 limits the parameters to ~1e-3 relative on
ill-conditioned Kurt fits. Everything works in float32 too.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from slicejax.brdf import BRDF
from slicejax.errors import InputError
from slicejax.metrics import mre_percent_np
from slicejax.models import fit_models, make_model, param_bounds
from slicejax.models.schema import ALBEDO, Schema, model_spec

__all__ = [
    "FIT_MODELS",
    "FitData",
    "FitInputError",
    "FitResult",
    "Layout",
    "canonical",
    "fit",
    "fit_prepared",
    "initial_points",
    "layout_for",
    "linearised_covariance",
    "model_from_physical",
    "prepare_data",
    "residuals",
    "residuals_physical",
    "solve",
    "to_physical",
    "to_unconstrained",
]

EPS_FRACTION = 1e-3
"""ε_c as a fraction of the channel's mean value (see the module docstring)."""

_CHANNELS = ("r", "g", "b")

AGREE_RTOL = 1e-4
"""Starts "agree" when their losses are within this of the best, relative (`fit_prepared`)."""

AGREE_RMS = 1e-8
"""...or closer than a loss of this RMS residual: far below any measurement's noise."""

FIT_MODELS = fit_models()
"""The library's models `fit` accepts (a model registered later is accepted too)."""


def _schema(model: str) -> Schema:
    return model_spec(model).schema


class FitInputError(InputError):
    """Bad input to a fit (the message is one line naming the bad value)."""


# --------------------------------------------------------------------------- layout


@dataclass(frozen=True)
class Layout:
    """Static description of the parameter vector of one fit (hashable: it is a static
    argument of the jitted solve).

    The vector `x` (physical) and `z` (unconstrained) have `len(names)` entries in the
    same order; `fields` says how to scatter them into the model's arrays.

    Attributes:
        model: one of `slicejax.models.fit_models()`: "kurt", "ward", "ward-duer", "ward-gmd".
        lobes: number of lobes (1 for a model without per-lobe parameters, e.g. Ward).
        shared_shape: whether the lobe shape (the schema's `shape` parameters: Kurt mx, my,
            alpha; Ward ax, ay) is one value for all three channels; weights and albedos
            (kd, ks, F0; rho_d, rho_s) stay per channel.
        free_gamma: whether γ is a fitted parameter (the last entry).
        gamma_deg: γ in DEGREES when it is fixed; when free, the first start's γ only.
        names: entry names, e.g. "kd.r", "lobes[0].mx" (shared), "lobes[0].ks.g", "gamma_deg".
        lo: lower bound of each entry (−inf for γ).
        hi: upper bound of each entry (+inf for γ).
        fields: (model field, index array as nested tuples) pairs: the model field's array
            is `x[index]` (shape (3,) or (L, 3); shared entries repeat an index).
    """

    model: str
    lobes: int
    shared_shape: bool
    free_gamma: bool
    gamma_deg: float
    names: tuple[str, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    fields: tuple[tuple[str, Any], ...]

    @property
    def size(self) -> int:
        return len(self.names)

    @property
    def bounded(self) -> np.ndarray:
        """Mask of the entries with a sigmoid transform (all but a free γ)."""
        return np.isfinite(np.asarray(self.lo))


def _as_tuple(a: np.ndarray):
    return tuple(_as_tuple(x) for x in a) if a.ndim else int(a)


def layout_for(
    model: str,
    lobes: int = 1,
    shared_shape: bool = False,
    free_gamma: bool = False,
    gamma_deg: float = 0.0,
) -> Layout:
    """The parameter layout of a fit.

    Args:
        model: one of `slicejax.models.fit_models()`.
        lobes: lobes L ≥ 1 (must be 1 for a model without per-lobe parameters: Ward).
        shared_shape: one lobe shape for all channels (see `Layout`).
        free_gamma: fit the orientation γ.
        gamma_deg: γ in DEGREES when it is fixed (when free: the first start's γ).

    Raises:
        FitInputError: unknown model, bad number of lobes, γ out of range.
    """
    fittable = fit_models()
    if model not in fittable:
        raise FitInputError(f"model = {model!r} is unknown (allowed: {', '.join(fittable)})")
    if isinstance(lobes, bool) or not isinstance(lobes, int | np.integer) or lobes < 1:
        raise FitInputError(f"lobes = {lobes!r} must be an integer >= 1")
    schema = _schema(model)
    if not schema.lobe and lobes != 1:
        multi = ", ".join(n for n in fittable if _schema(n).lobe)
        raise FitInputError(f"lobes = {lobes}: the {model} model has one lobe (lobes apply to {multi} only)")
    bounds = param_bounds(model)
    g = bounds["gamma_deg"]
    if not (math.isfinite(gamma_deg) and g.contains(float(gamma_deg))):
        raise FitInputError(f"gamma_deg = {gamma_deg!r} is out of range {g}")
    names: list[str] = []
    lo: list[float] = []
    hi: list[float] = []

    def add(name: str, key: str) -> int:
        names.append(name)
        lo.append(bounds[key].lo)
        hi.append(bounds[key].hi)
        return len(names) - 1

    def per_channel(prefix: str, key: str, shared: bool) -> np.ndarray:
        if shared:
            return np.full(3, add(prefix + key, key))
        return np.array([add(f"{prefix}{key}.{c}", key) for c in _CHANNELS])

    # the model's top-level parameters first, then each lobe's (the material-file order)
    fields: list[tuple[str, Any]] = [(k, _as_tuple(per_channel("", k, shared_shape and p.shape)))
                                     for k, p in schema.top.items()]
    if schema.lobe:
        per_lobe = {k: [] for k in schema.lobe}
        for i in range(lobes):
            for k, p in schema.lobe.items():
                per_lobe[k].append(per_channel(f"lobes[{i}].", k, shared_shape and p.shape))
        fields += [(k, _as_tuple(np.stack(v))) for k, v in per_lobe.items()]
    if free_gamma:
        names.append("gamma_deg")
        lo.append(-math.inf)
        hi.append(math.inf)
    return Layout(model, int(lobes), bool(shared_shape), bool(free_gamma), float(gamma_deg),
                  tuple(names), tuple(lo), tuple(hi), tuple(fields))


# --------------------------------------------------------------------------- transforms


def _bounds_arrays(layout: Layout, dtype) -> tuple[Array, Array, np.ndarray]:
    lo = np.asarray(layout.lo)
    hi = np.asarray(layout.hi)
    m = layout.bounded
    lo_f = jnp.asarray(np.where(m, lo, 0.0), dtype)
    span = jnp.asarray(np.where(m, hi - lo, 1.0), dtype)
    return lo_f, span, m


def to_physical(layout: Layout, z: Float[Array, " p"]) -> Float[Array, " p"]:
    """Unconstrained z → physical x (γ: radians → DEGREES, not wrapped)."""
    lo, span, m = _bounds_arrays(layout, z.dtype)
    scale = jnp.asarray(np.where(m, 1.0, 180.0 / np.pi), z.dtype)
    return jnp.where(jnp.asarray(m), lo + span * jax.nn.sigmoid(z), z * scale)


def to_unconstrained(layout: Layout, x: Float[Array, " p"]) -> Float[Array, " p"]:
    """Physical x → z; x at a bound maps to a large finite z (clipped a few ulps inside)."""
    x = jnp.asarray(x)
    lo, span, m = _bounds_arrays(layout, x.dtype)
    tiny = 4 * float(jnp.finfo(x.dtype).eps)  # 1 − tiny must stay < 1 in float32 too
    u = jnp.clip((x - lo) / span, tiny, 1.0 - tiny)
    return jnp.where(jnp.asarray(m), jnp.log(u) - jnp.log1p(-u), x * (np.pi / 180.0))


def log_abs_det_jacobian(layout: Layout, z: Float[Array, " p"]) -> Float[Array, ""]:
    """log |dx/dz| summed over entries: turns a flat prior in x into a density in z."""
    lo, span, m = _bounds_arrays(layout, z.dtype)
    per = jnp.log(span) - jax.nn.softplus(z) - jax.nn.softplus(-z)
    return jnp.sum(jnp.where(jnp.asarray(m), per, 0.0))


def model_from_physical(layout: Layout, x: Float[Array, " p"]) -> BRDF:
    """The model whose parameters are the physical vector x (jit/vmap/grad-able)."""
    arrays = {name: x[np.asarray(idx)] for name, idx in layout.fields}
    if layout.free_gamma:
        gamma = x[-1] * (jnp.pi / 180.0)
    else:
        gamma = jnp.asarray(math.radians(layout.gamma_deg), x.dtype)
    return model_spec(layout.model)(gamma=gamma, **arrays)


def model_from_unconstrained(layout: Layout, z: Float[Array, " p"]) -> BRDF:
    return model_from_physical(layout, to_physical(layout, z))


# --------------------------------------------------------------------------- data


class FitData(eqx.Module):
    """Samples prepared for the residual (arrays only, so it is a jit argument).

    Attributes:
        dirs: direction pairs, RADIANS, (N, 4).
        values: data, 1/sr, (N, 3), negatives clipped to 0.
        weight: sqrt(cos θi cos θv), (N,).
        eps: ε_c per channel, 1/sr, (3,).
        log_target: log(ε_c + values), (N, 3).
    """

    dirs: Float[Array, "n 4"]
    values: Float[Array, "n 3"]
    weight: Float[Array, " n"]
    eps: Float[Array, " 3"]
    log_target: Float[Array, "n 3"]

    @property
    def n(self) -> int:
        return int(self.values.shape[0])


def prepare_data(dirs_deg, values) -> FitData:
    """Validate samples and precompute what the residual needs (host side).

    Args:
        dirs_deg: (N, 4) direction pairs θi, φi, θv, φv in DEGREES, θ in [0, 90].
        values: (N, 3) RGB values in 1/sr; negatives (noise on dark samples) are clipped
            to 0, which the log residual's ε floor handles.

    Returns:
        The `FitData` in the default JAX float dtype.

    Raises:
        FitInputError: empty table, wrong shapes, NaN/inf, θ out of range, a channel
            that is zero everywhere.
    """
    try:
        d = np.asarray(dirs_deg, dtype=np.float64)
        v = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise FitInputError(f"samples are not numeric arrays ({e})") from None
    if d.size == 0 or v.size == 0:
        raise FitInputError("the sample table is empty: nothing to fit")
    if d.ndim != 2 or d.shape[1] != 4:
        raise FitInputError(f"directions have shape {d.shape}; expected (N, 4) (theta_i, phi_i, theta_v, phi_v)")
    if v.shape != (d.shape[0], 3):
        raise FitInputError(f"values have shape {v.shape}; expected ({d.shape[0]}, 3) (RGB per direction pair)")
    for what, a in (("directions", d), ("values", v)):
        bad = ~np.isfinite(a)
        if bad.any():
            row = int(np.flatnonzero(bad.any(axis=1))[0])
            raise FitInputError(
                f"{int(bad.any(axis=1).sum())} sample(s) have non-finite {what} (NaN or inf), first at row {row}"
            )
    th = d[:, [0, 2]]
    if (th < 0).any() or (th > 90).any():
        row = int(np.flatnonzero(((th < 0) | (th > 90)).any(axis=1))[0])
        raise FitInputError(f"row {row}: theta {th[row].tolist()} outside [0, 90] degrees")
    v = np.maximum(v, 0.0)
    mean = v.mean(axis=0)
    if (mean <= 0).any():
        c = _CHANNELS[int(np.flatnonzero(mean <= 0)[0])]
        raise FitInputError(f"channel {c} is zero in every sample: a log-residual fit needs some signal")
    dtype = jnp.zeros(()).dtype
    eps = EPS_FRACTION * mean
    rad = np.deg2rad(d)
    w = np.sqrt(np.clip(np.cos(rad[:, 0]) * np.cos(rad[:, 2]), 0.0, None))
    return FitData(
        dirs=jnp.asarray(rad, dtype),
        values=jnp.asarray(v, dtype),
        weight=jnp.asarray(w, dtype),
        eps=jnp.asarray(eps, dtype),
        log_target=jnp.asarray(np.log(eps + v), dtype),
    )


def residuals_physical(layout: Layout, x: Float[Array, " p"], data: FitData) -> Float[Array, "n 3"]:
    """Weighted log residuals (module docstring) at physical parameters x."""
    f = jax.vmap(model_from_physical(layout, x))(data.dirs)
    return data.weight[:, None] * (jnp.log(data.eps + f) - data.log_target)


def residuals(layout: Layout, z: Float[Array, " p"], data: FitData) -> Float[Array, "n 3"]:
    """Weighted log residuals at unconstrained parameters z (what the solver sees)."""
    return residuals_physical(layout, to_physical(layout, z), data)


def loss(layout: Layout, z, data: FitData) -> Float[Array, ""]:
    """0.5 Σ r² (Optimistix's least-squares objective)."""
    r = residuals(layout, z, data)
    return 0.5 * jnp.sum(r * r)


# --------------------------------------------------------------------------- solve


def _kernel(layout: Layout) -> Layout:
    """The layout as a jit key: a free γ's start value must not cause a recompile."""
    return dataclasses.replace(layout, gamma_deg=0.0) if layout.free_gamma else layout


@eqx.filter_jit
def _solve_starts(layout: Layout, data: FitData, z0: Float[Array, "s p"], max_steps: int, rtol: float, atol: float):
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.Cholesky()))

    def one(z_start):
        sol = optx.least_squares(
            lambda z, d: residuals(layout, z, d), solver, z_start, args=data, max_steps=max_steps, throw=False
        )
        return sol.value, loss(layout, sol.value, data), sol.stats["num_steps"], sol.result == optx.RESULTS.successful

    return jax.vmap(one)(z0)


def solve(layout: Layout, data: FitData, z0, max_steps: int = 400, rtol: float = 1e-8, atol: float = 1e-10):
    """Levenberg–Marquardt from each row of z0 (batched with vmap).

    Args:
        layout: the parameter layout.
        data: prepared samples.
        z0: (S, P) unconstrained starts.
        max_steps: iteration cap per start.
        rtol, atol: Optimistix's termination tolerances on the step and the objective.

    Returns:
        (z (S, P), loss (S,), steps (S,), converged (S,)) as NumPy arrays.
    """
    z0 = jnp.asarray(z0, data.values.dtype)
    out = _solve_starts(_kernel(layout), data, z0, int(max_steps), float(rtol), float(atol))
    return tuple(np.asarray(a) for a in out)


def initial_points(layout: Layout, data: FitData, starts: int, seed: int) -> np.ndarray:
    """Seeded starting points (S, P) in unconstrained space.

    Start 0 is deterministic: diffuse albedo (`schema.ALBEDO`) = π × the 10th percentile of
    each channel (the darkest samples are mostly diffuse), the other parameters at their
    schema's `typical` value, γ = `layout.gamma_deg`.
    The others scale the albedo by a log-uniform factor in [1/3, 1] and draw the other
    parameters from their schema's `start` range, γ uniformly in [−90°, 90°).
    """
    schema = _schema(layout.model)
    rng = np.random.default_rng(seed)
    v = np.asarray(data.values)
    kd0 = np.pi * np.percentile(v, 10, axis=0)
    # per name the base key ("lobes[0].ks.r" -> "ks"), the channel index (or None)
    xs = np.empty((starts, layout.size))
    for j, name in enumerate(layout.names):
        if name == "gamma_deg":
            xs[0, j] = layout.gamma_deg  # the caller's guess (0 unless given)
            xs[1:, j] = rng.uniform(-90.0, 90.0, starts - 1)
            continue
        parts = name.split(".")
        key = parts[1] if name.startswith("lobes[") else parts[0]
        chan = _CHANNELS.index(parts[-1]) if parts[-1] in _CHANNELS else None
        lo, hi = layout.lo[j], layout.hi[j]
        param = schema.params[key]
        if param.start == ALBEDO:
            base = kd0[chan]
            vals = np.concatenate([[base], base * np.exp(rng.uniform(np.log(1 / 3), 0.0, starts - 1))])
        else:
            kind, a, b = param.start
            if kind == "log":
                draw = np.exp(rng.uniform(np.log(a), np.log(b), starts - 1))
            else:
                draw = rng.uniform(a, b, starts - 1)
            vals = np.concatenate([[param.typical], draw])
        # keep starts strictly inside the bounds, where the sigmoid is not saturated
        xs[:, j] = np.clip(vals, lo + 1e-3 * (hi - lo), hi - 1e-3 * (hi - lo))
    return np.asarray(to_unconstrained(layout, jnp.asarray(xs)))


# --------------------------------------------------------------------------- result


@dataclass(frozen=True)
class FitResult:
    """A fitted model (host side).

    Attributes:
        model: model name.
        layout: the parameter layout (lobes, shared_shape, free_gamma, names).
        x: fitted physical parameter vector, `layout.names` order (γ in DEGREES).
        params: per-channel parameters in the material-file form (`make_model` accepts
            it): each value [r, g, b]; Kurt: {"kd", "lobes": [{"ks", "F0", "mx", "my",
            "alpha"}, …]}, lobes sorted from narrowest to widest (mean mx·my).
        gamma_deg: orientation, DEGREES; when fitted, in [−45, 45) (see `canonical`).
        stderr: linearised standard errors of x (σ̂² (JᵀJ)⁻¹ with σ̂² = Σr²/(m − p)); inf
            where the data do not determine a parameter (e.g. γ of an isotropic fit).
        loss: 0.5 Σ r² at the optimum (dimensionless; r are weighted log residuals).
        rms: sqrt(mean r²), a typical weighted relative error (dimensionless).
        mre_percent: mean relative error |f_model − f_data| / f_data over the fitted
            samples and channels with f_data > 0, percent.
        iterations: LM steps of the winning start (both phases).
        converged: whether the winning start met Optimistix's criterion or stalled
            before `max_steps` (termination "tolerance" or "loss_stalled"); never at the cap.
        n_points: number of direction pairs fitted.
        start_losses: final loss of every start run (starts_run,).
        seed: seed of the starts.
        termination: "tolerance" (Optimistix's criterion), "loss_stalled" (loss changed
            < stall_rtol relative over a round; see `fit_prepared`), "max_steps" (the step
            cap) or "non_finite".
        extra: further JSON-friendly entries for `to_dict` (callers may add provenance).
        start_steps: LM steps of every start run (starts_run,).
        start_terminations: why every start run stopped (`fit_prepared`).
        starts_total: starts asked for (None: as many as were run).
        starts_agreeing: starts run whose loss is within `AGREE_RTOL` of the best (or
            closer than a loss of `AGREE_RMS` residuals: exact fits).
        stopped_early: the fit skipped starts because `agree` of them agreed.
    """

    model: str
    layout: Layout
    x: np.ndarray
    params: dict
    gamma_deg: float
    stderr: np.ndarray
    loss: float
    rms: float
    mre_percent: float
    iterations: int
    converged: bool
    n_points: int
    start_losses: np.ndarray
    seed: int
    termination: str = "tolerance"
    extra: dict = field(default_factory=dict)
    start_steps: np.ndarray | None = None
    start_terminations: tuple[str, ...] = ()
    starts_total: int | None = None
    starts_agreeing: int = 0
    stopped_early: bool = False

    @property
    def starts_run(self) -> int:
        return len(self.start_losses)

    @property
    def brdf(self) -> BRDF:
        """The fitted model as a `BRDF` (through `make_model`, so it is range-checked)."""
        return make_model(self.model, self.params, self.gamma_deg)

    @property
    def names(self) -> tuple[str, ...]:
        return self.layout.names

    def to_dict(self) -> dict:
        """JSON-friendly summary (keys include model, params, mre_percent)."""
        return {
            "model": self.model,
            "lobes": self.layout.lobes,
            "shared_shape": self.layout.shared_shape,
            "free_gamma": self.layout.free_gamma,
            "params": self.params,
            "gamma_deg": self.gamma_deg,
            "mre_percent": self.mre_percent,
            "loss": self.loss,
            "rms": self.rms,
            "iterations": self.iterations,
            "converged": self.converged,
            "termination": self.termination,
            "n_points": self.n_points,
            "starts": self.starts_total or len(self.start_losses),
            "starts_run": len(self.start_losses),
            "starts_agreeing": self.starts_agreeing,
            "seed": self.seed,
            "stderr": {n: float(s) for n, s in zip(self.names, self.stderr)},
            **self.extra,
        }


def _wrap_deg(g: float) -> float:
    """γ modulo 180° into [−90, 90): the models are invariant under γ → γ + 180°."""
    return float((g + 90.0) % 180.0 - 90.0)


def params_from_physical(layout: Layout, x: np.ndarray) -> tuple[dict, float]:
    """Physical vector → (material-form params with [r, g, b] lists, γ in degrees as stored)."""
    x = np.asarray(x, np.float64)
    arrays = {name: x[np.asarray(idx)] for name, idx in layout.fields}
    gamma = float(x[-1]) if layout.free_gamma else layout.gamma_deg
    schema = _schema(layout.model)
    params: dict[str, Any] = {k: arrays[k].tolist() for k in schema.top}
    if schema.lobe:
        params["lobes"] = [{k: arrays[k][i].tolist() for k in schema.lobe} for i in range(layout.lobes)]
    return params, gamma


def physical_from_params(layout: Layout, params: dict, gamma_deg: float = 0.0) -> np.ndarray:
    """Material-form params → physical vector (inverse of `params_from_physical`; shared
    entries take the first channel's value)."""
    x = np.empty(layout.size)
    schema = _schema(layout.model)
    for name, idx in layout.fields:
        if schema.params[name].lobe:
            vals = np.asarray([np.broadcast_to(lobe[name], 3) for lobe in params["lobes"]], np.float64)
        else:
            vals = np.broadcast_to(np.asarray(params[name], np.float64), 3)
        idx = np.asarray(idx)
        # write in reverse so a shared index keeps the first channel's value
        x[idx.reshape(-1)[::-1]] = np.asarray(vals).reshape(-1)[::-1]
    if layout.free_gamma:
        x[-1] = gamma_deg
    return x


def canonical(layout: Layout, x: np.ndarray) -> np.ndarray:
    """The canonical one of the physically identical parameter vectors equal to x.

    Two symmetries make optima non-unique, and results would not compare without this:
    lobes are exchangeable (sorted here narrowest first, by the mean product of the schema's
    `axes`, Kurt's mx·my), and with γ free, (γ, mx, my) ≡ (γ + 90°, my, mx) (and γ ≡ γ +
    180°): the free γ is brought into [−45°, 45°), swapping the two roughnesses (`axes`) of
    every lobe when that takes a 90° turn. A model without `axes` gets γ modulo 180° only.
    """
    params, gamma = params_from_physical(layout, x)
    schema = _schema(layout.model)
    if layout.free_gamma:
        g180 = _wrap_deg(gamma)
        g90 = float((g180 + 45.0) % 90.0 - 45.0) if schema.axes else g180
        if abs(g90 - g180) > 1.0:  # a quarter turn: the axes trade places
            a, b = schema.axes
            for t in params["lobes"] if schema.params[a].lobe else [params]:
                t[a], t[b] = t[b], t[a]
        gamma = g90
    if schema.lobe and schema.axes and layout.lobes > 1:
        a, b = schema.axes
        width = [float(np.mean(np.asarray(lb[a]) * np.asarray(lb[b]))) for lb in params["lobes"]]
        params["lobes"] = [params["lobes"][i] for i in np.argsort(width, kind="stable")]
    return physical_from_params(layout, params, gamma)


@eqx.filter_jit
def _jac_physical(layout: Layout, x, data: FitData):
    return jax.jacfwd(lambda y: residuals_physical(layout, y, data).reshape(-1))(x)


def linearised_covariance(layout: Layout, x, data: FitData) -> tuple[np.ndarray, np.ndarray]:
    """Linearised covariance of the physical parameters at an optimum.

    cov = σ̂² (JᵀJ)⁻¹ with J = ∂r/∂x and σ̂² = Σr²/(m − p): exact to first order when
    the residuals are iid N(0, σ²) (the noise model of `slicejax.fit.mcmc`).

    Returns:
        (cov (P, P), jacobian (m, P)); directions with a singular JᵀJ get inf variance.
    """
    x = jnp.asarray(x, data.values.dtype)
    J = np.asarray(_jac_physical(_kernel(layout), x, data), np.float64)
    r = np.asarray(residuals_physical(layout, x, data), np.float64).reshape(-1)
    m, p = J.shape
    s2 = float(r @ r) / max(m - p, 1)
    # eigen-decomposition: a (near-)null direction of JᵀJ is a parameter combination the
    # data do not constrain; give it infinite variance instead of a pinv's silent zero
    jtj = J.T @ J
    scale = np.sqrt(np.maximum(np.diag(jtj), 1e-300))
    evals, evecs = np.linalg.eigh(jtj / np.outer(scale, scale))
    tol = evals.max(initial=0.0) * 1e-12
    inv = np.where(evals > tol, 1.0 / np.where(evals > tol, evals, 1.0), np.inf)
    with np.errstate(invalid="ignore"):
        cov_n = (evecs * inv) @ evecs.T
        null = evecs[:, evals <= tol]
        if null.size:
            affected = (np.abs(null) > 1e-6).any(axis=1)
            cov_n[affected, :] = np.inf
            cov_n[:, affected] = np.inf
        cov = s2 * cov_n / np.outer(scale, scale)
    return cov, J


def fit(
    dirs_deg,
    values,
    model: str = "kurt",
    *,
    lobes: int = 1,
    shared_shape: bool = False,
    free_gamma: bool = False,
    gamma_deg: float = 0.0,
    starts: int = 8,
    seed: int = 0,
    max_steps: int = 400,
    rtol: float = 1e-8,
    atol: float = 1e-10,
    explore_steps: int = 40,
    stall_rtol: float = 1e-6,
    agree: int = 0,
    agree_rtol: float = AGREE_RTOL,
    progress: Callable[[dict], None] | None = None,
) -> FitResult:
    """Fit a model to BRDF samples by Levenberg–Marquardt from several seeded starts.

    Args:
        dirs_deg: (N, 4) direction pairs θi, φi, θv, φv, DEGREES.
        values: (N, 3) RGB values, 1/sr.
        model: one of `slicejax.models.fit_models()` ("kurt", "ward", "ward-duer", "ward-gmd").
        lobes: number of lobes (1..L; 1 for a model without per-lobe parameters).
        shared_shape: one lobe shape (roughness, alpha) for all channels.
        free_gamma: fit the orientation γ; else it is fixed at `gamma_deg`.
        gamma_deg: fixed orientation, DEGREES (with `free_gamma`: the first start's γ).
        starts: number of seeded starts (≥ 1).
        seed: seed of the starts.
        max_steps: LM iteration cap per start.
        rtol, atol: LM termination tolerances (Optimistix's Cauchy criterion on the step
            and the objective).
        explore_steps: LM steps per round (all starts together; see `fit_prepared`).
        stall_rtol: a round that lowers the best loss by less than this (relative) ends
            the fit as converged ("loss_stalled").
        agree: stop after K starts agree on the best loss (run in groups of K; 0: run
            all starts together; see `fit_prepared`).
        agree_rtol: relative tolerance of that agreement.
        progress: called with a dict after every round and start (`fit_prepared`).

    Returns:
        The `FitResult` of the start with the lowest loss.

    Raises:
        FitInputError: unknown model, empty table, NaN values, bad shapes or options,
            fewer residuals than parameters.
    """
    layout = layout_for(model, lobes, shared_shape, free_gamma, gamma_deg)
    if isinstance(starts, bool) or not isinstance(starts, int | np.integer) or starts < 1:
        raise FitInputError(f"starts = {starts!r} must be an integer >= 1")
    if isinstance(agree, bool) or not isinstance(agree, int | np.integer) or agree < 0:
        raise FitInputError(f"agree = {agree!r} must be an integer >= 0")
    data = prepare_data(dirs_deg, values)
    if 3 * data.n <= layout.size:
        raise FitInputError(
            f"{data.n} samples give {3 * data.n} residuals for {layout.size} parameters of "
            f"{model} (lobes={lobes}); give more samples or fewer parameters"
        )
    return fit_prepared(layout, data, starts=starts, seed=seed, max_steps=max_steps, rtol=rtol, atol=atol,
                        explore_steps=explore_steps, stall_rtol=stall_rtol, agree=agree, agree_rtol=agree_rtol,
                        progress=progress)


def fit_prepared(layout: Layout, data: FitData, *, starts: int = 8, seed: int = 0, max_steps: int = 400,
                 rtol: float = 1e-8, atol: float = 1e-10, explore_steps: int = 40,
                 stall_rtol: float = 1e-6, agree: int = 0, agree_rtol: float = AGREE_RTOL,
                 progress: Callable[[dict], None] | None = None) -> FitResult:
    """`fit` on already prepared data and layout (same arguments).

    The starts run together under `vmap` in rounds of at most `explore_steps` LM steps,
    each round continuing from where the last one stopped, until the best start (lowest
    loss) has converged or `max_steps` are spent. Rounds rather than one long solve
    because under `vmap` every start pays for the slowest: a start stuck near a bound
    would otherwise cost `max_steps` for all; and every round reuses one compiled solve
    (the step cap is static), where a separate "polish the best" solve would compile again.

    Convergence is either Optimistix's criterion (step and objective both below the
    tolerances) or, between rounds, a best loss that changed by less than `stall_rtol`
    (1e-6) relative over a whole round: far below what moves the MRE, whose square-law
    counterpart the loss is. The second catches parameters going to a bound of their range
    (Kurt's F0 → 1 or α → 1 on real data): their z creeps towards ±∞ with ever smaller
    effect, so the step criterion in z is never met although the fit is done. A fit whose
    best start spent `max_steps` without meeting Optimistix's criterion is "max_steps", not
    converged, even when its last round stalled.

    With `agree` = K > 0 the starts run in groups of K, in order, and the fit stops after
    the first group at which K of the starts run so far end within `agree_rtol` (relative)
    of the best loss: several starts finding the same optimum is the evidence the other
    starts are there to give. `agree` = 0 runs all starts in one group.

    `progress`, when given, is called with a dict after every round ({"event": "round",
    "group", "first", "last", "steps", "max_steps", "best_loss"}), for every start at the
    end of its group ({"event": "start", "index", "loss", "steps", "termination"}) and
    once at the end ({"event": "done", "starts_run", "starts", "starts_agreeing",
    "stopped_early"}).
    """
    z_all = initial_points(layout, data, int(starts), int(seed))
    S = len(z_all)
    agree = max(0, int(agree))
    size = S if agree == 0 or agree >= S else agree
    per_round = max(1, min(int(explore_steps), int(max_steps)))
    z_run, loss_run, steps_run, term_run = [], [], [], []
    floor = 0.5 * 3 * data.n * AGREE_RMS**2  # exact fits agree however tiny their losses
    agreeing, stopped_early = 0, False
    for group, first in enumerate(range(0, S, size)):
        zg = z_all[first:first + size]
        n_real = len(zg)
        if n_real < size:  # pad with copies of the last start: one compiled solve for every group
            zg = np.concatenate([zg, np.repeat(zg[-1:], size - n_real, axis=0)])
        z, losses, total, ok, termination = _rounds(layout, data, zg, per_round, max_steps, rtol, atol,
                                                     stall_rtol, progress, group, first, first + n_real)
        best = int(np.argmin(losses[:n_real]))
        for i in range(n_real):
            reason = _start_termination(i, best, losses, total, ok, termination, per_round, max_steps)
            z_run.append(z[i])
            loss_run.append(float(losses[i]))
            steps_run.append(int(total[i]))
            term_run.append(reason)
            if progress is not None:
                progress({"event": "start", "index": first + i, "loss": float(losses[i]),
                          "steps": int(total[i]), "termination": reason})
        all_losses = np.asarray(loss_run)
        agreeing = _agreeing(all_losses, agree_rtol, floor)
        if agree and agreeing >= agree and first + n_real < S:
            stopped_early = True
            break
    losses = np.asarray(loss_run)
    best = int(np.argmin(losses))
    termination = term_run[best]
    converged = termination in ("tolerance", "loss_stalled")
    if progress is not None:
        progress({"event": "done", "starts_run": len(loss_run), "starts": S, "starts_agreeing": agreeing,
                  "stopped_early": stopped_early})
    z, total = np.asarray(z_run), np.asarray(steps_run)
    z_best, n_steps = z[best], int(total[best])
    x = canonical(layout, np.asarray(to_physical(layout, jnp.asarray(z_best)), np.float64))
    params, gamma = params_from_physical(layout, x)
    cov, _ = linearised_covariance(layout, x, data)
    xj = jnp.asarray(x, data.values.dtype)
    r = np.asarray(residuals_physical(layout, xj, data), np.float64)
    f = np.asarray(jax.vmap(model_from_physical(layout, xj))(data.dirs), np.float64)
    mre = mre_percent_np(np.asarray(data.values, np.float64), f)
    with np.errstate(invalid="ignore"):
        stderr = np.sqrt(np.diag(cov))
    return FitResult(
        model=layout.model,
        layout=layout,
        x=x,
        params=params,
        gamma_deg=gamma,
        stderr=np.where(np.isfinite(stderr), stderr, np.inf),
        loss=0.5 * float(np.sum(r * r)),
        rms=float(np.sqrt(np.mean(r * r))),
        mre_percent=mre,
        iterations=n_steps,
        converged=converged,
        n_points=data.n,
        start_losses=losses,
        seed=int(seed),
        termination=termination,
        start_steps=total,
        start_terminations=tuple(term_run),
        starts_total=S,
        starts_agreeing=agreeing,
        stopped_early=stopped_early,
    )


def _agreeing(losses: np.ndarray, agree_rtol: float, floor: float = 0.0) -> int:
    """How many finite losses lie within agree_rtol (relative; at least `floor`) of the lowest."""
    fin = losses[np.isfinite(losses)]
    if not fin.size:
        return 0
    best = float(fin.min())
    return int(np.sum(fin <= best + max(agree_rtol * abs(best), floor)))


def _rounds(layout, data, z, per_round, max_steps, rtol, atol, stall_rtol, progress, group, first, last):
    """The rounds of one group of starts (`fit_prepared`): (z, losses, steps, ok, termination
    of the best)."""
    total = np.zeros(len(z), dtype=int)
    previous = np.inf
    while True:
        z, losses, steps, ok = solve(layout, data, z, per_round, rtol, atol)
        total += steps
        losses = np.where(np.isfinite(losses), losses, np.inf)
        best = int(np.argmin(losses))
        converged = bool(ok[best])  # met the tolerances (else: stopped at the round's cap)
        capped = total[best] + per_round > max_steps
        termination = "tolerance" if converged else "max_steps"
        stalled = not converged and previous - losses[best] <= stall_rtol * losses[best]
        if stalled and total[best] < max_steps:
            converged, termination = True, "loss_stalled"
        if progress is not None:
            progress({"event": "round", "group": group, "first": first, "last": last, "steps": int(total[best]),
                      "max_steps": int(max_steps), "best_loss": float(losses[best])})
        if not np.isfinite(losses[best]):
            termination = "non_finite"
        if converged or stalled or capped or not np.isfinite(losses[best]):
            break
        previous = losses[best]
    return z, losses, total, ok, termination


def _start_termination(i, best, losses, total, ok, termination, per_round, max_steps) -> str:
    """Why start i of a group stopped: "tolerance", "loss_stalled" (the best only),
    "max_steps", "non_finite" or "unfinished" (its group stopped when its best was done)."""
    if not np.isfinite(losses[i]):
        return "non_finite"
    if ok[i]:
        return "tolerance"
    if i == best:
        return termination
    if total[i] + per_round > max_steps:
        return "max_steps"
    return "unfinished"
