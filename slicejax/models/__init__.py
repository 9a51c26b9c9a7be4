"""Analytic BRDF models (pure JAX) and the registry that builds them from parameters.

Models: `Kurt` (Kurt et al. 2010, L lobes), `Ward` (variants "ward", "ward-duer",
"ward-gmd", one implementation), `Lambert`. Each is an `equinox.Module` evaluated at ONE
direction pair in radians, returning RGB in 1/sr; batch with `jax.vmap`. Each declares its
parameters in its own file (`SCHEMA`, see `slicejax.models.schema`) and registers its
names there; this package imports every module in it, so a new model is one new file.

`make_model(name, params, gamma_deg)` builds one from host-side per-channel parameters
(a number means grey, i.e. the same value on all three channels); `param_bounds(name)`
gives the allowed range of each parameter, shared by the material loader and fitting.
"""

from __future__ import annotations

import importlib
import math
import pkgutil
from collections.abc import Mapping
from typing import Any

from slicejax._jit import device_array
from slicejax.brdf import BRDF

from .kurt import COS_EPS as COS_EPS
from .kurt import Kurt as Kurt
from .kurt import beckmann_d as beckmann_d
from .kurt import half_vector_geometry as half_vector_geometry
from .lambert import Lambert as Lambert
from .schema import GAMMA_DEG, model_spec
from .schema import MODELS as MODELS
from .schema import Interval as Interval
from .schema import Schema as Schema
from .schema import fit_models as fit_models
from .schema import register as register
from .ward import WARD_VARIANTS as WARD_VARIANTS
from .ward import Ward as Ward

for _m in pkgutil.iter_modules(__path__):  # a model in a new file registers itself on import
    importlib.import_module(f"{__name__}.{_m.name}")
del _m


def param_bounds(model_name: str) -> dict[str, Interval]:
    """Allowed range of every parameter of a model.

    Args:
        model_name: a key of `MODELS`.

    Returns:
        `{param: Interval(lo, hi)}` (an `Interval` unpacks as `(lo, hi)`; `str()` shows
        whether an end is open). Per-channel parameters are dimensionless;
        `gamma_deg` is in degrees. For "kurt" the lobe parameters ks, F0, mx, my, alpha
        apply to every lobe.

    Raises:
        ValueError: unknown model.
    """
    return model_spec(model_name).schema.bounds()


def _fmt(value: Any) -> str:
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return repr(value)


def _number(value: Any) -> float | None:
    """The float of a real number, or None for anything else (bools and strings too)."""
    if isinstance(value, bool | str | bytes):
        return None
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def check_range(key: str, value: Any, interval: Interval) -> float:
    """One scalar parameter checked against its range.

    Raises:
        ValueError: one line naming `key`, the value and the allowed range.
    """
    x = _number(value)
    if x is None or getattr(value, "ndim", 0) != 0:
        raise ValueError(f"{key} = {_fmt(value)} must be a number in {interval}")
    if not interval.contains(x):
        raise ValueError(f"{key} = {_fmt(value)} is out of range {interval}")
    return x


def _channels(key: str, value: Any, interval: Interval) -> tuple[float, float, float]:
    """A per-channel parameter: a number (grey) or 3 numbers (R, G, B), each in range."""
    what = f"must be a number or a list of 3 numbers (R, G, B) in {interval}"
    if _number(value) is not None and getattr(value, "ndim", 0) == 0:
        values = [value] * 3
    else:
        try:
            values = list(value)
        except TypeError:
            raise ValueError(f"{key} = {_fmt(value)} {what}") from None
        if len(values) != 3 or any(_number(v) is None for v in values):
            raise ValueError(f"{key} = {_fmt(value)} {what}")
    floats = [float(v) for v in values]
    if not all(interval.contains(v) for v in floats):
        raise ValueError(f"{key} = {_fmt(value)} is out of range {interval}")
    return floats[0], floats[1], floats[2]


def _table(prefix: str, table: Any, allowed: Mapping[str, Interval], extra=()) -> dict:
    """Check the keys of one table and convert its per-channel entries."""
    if not isinstance(table, Mapping):
        raise ValueError(f"{prefix.rstrip('.') or 'params'} must be a table, got {_fmt(table)}")
    names = [*allowed, *extra]
    for key in table:
        if key not in names:
            raise ValueError(f"unknown key {prefix}{key} (allowed keys: {', '.join(names)})")
    out = {}
    for key, interval in allowed.items():
        if key not in table:
            raise ValueError(f"missing key {prefix}{key} (allowed range {interval})")
        out[key] = _channels(prefix + key, table[key], interval)
    return out


def normalize_params(model_name: str, params: Mapping[str, Any], prefix: str = "") -> dict:
    """Validate host-side parameters and resolve each to per-channel form.

    Args:
        model_name: a key of `MODELS`.
        params: per-channel parameters (a number = grey, or 3 numbers R, G, B); for
            "kurt", `{"kd": ..., "lobes": [{"ks", "F0", "mx", "my", "alpha"}, ...]}`.
        prefix: prepended to key names in error messages (the loader passes "params.").

    Returns:
        A new dict with every per-channel value a 3-tuple of floats (lobes: a list of
        such dicts), in canonical key order.

    Raises:
        ValueError: one line naming the unknown model, or the key at fault and its range.
    """
    schema = model_spec(model_name).schema
    top = {k: p.bounds for k, p in schema.top.items()}
    if not schema.lobe:
        return _table(prefix, params, top)
    out = _table(prefix, params, top, extra=("lobes",))
    lobe_bounds = {k: p.bounds for k, p in schema.lobe.items()}
    lobe_keys = ", ".join(lobe_bounds)
    if "lobes" not in params:
        raise ValueError(f"missing key {prefix}lobes (a list of lobe tables with keys {lobe_keys})")
    lobes = params["lobes"]
    if isinstance(lobes, Mapping | str) or not hasattr(lobes, "__len__") or len(lobes) == 0:
        raise ValueError(f"{prefix}lobes = {_fmt(lobes)} must be a non-empty list of lobe tables with keys {lobe_keys}")
    out["lobes"] = [_table(f"{prefix}lobes[{i}].", lobe, lobe_bounds) for i, lobe in enumerate(lobes)]
    return out


def make_model(name: str, params: Mapping[str, Any], gamma_deg: float = 0.0) -> BRDF:
    """Build a model from host-side per-channel parameters (not for use inside jit).

    Args:
        name: a key of `MODELS` ("kurt", "ward", "ward-duer", "ward-gmd", "lambert").
        params: see `normalize_params`; e.g. `{"rho_d": 0.1, "rho_s": 0.33, "ax": 0.05,
            "ay": 0.16}` or `{"kd": [0.1, 0.1, 0.2], "lobes": [{"ks": 1, "F0": 0.9,
            "mx": 0.1, "my": 0.3, "alpha": 0.5}]}`.
        gamma_deg: orientation of the anisotropy axis from x, DEGREES, in [-180, 180].

    Returns:
        The model (a `BRDF`), its fields jnp arrays: per-channel (3,), Kurt lobes (L, 3),
        gamma () in radians.

    Raises:
        ValueError: unknown model, unknown/missing parameter or value out of range.
    """
    p = normalize_params(name, params)
    gamma = math.radians(check_range("gamma_deg", gamma_deg, GAMMA_DEG))
    spec = model_spec(name)
    fields = {k: device_array(p[k]) for k in spec.schema.top}
    fields.update({k: device_array([lobe[k] for lobe in p["lobes"]]) for k in spec.schema.lobe})
    return spec(**fields, gamma=gamma)


__all__ = [
    "COS_EPS",
    "MODELS",
    "WARD_VARIANTS",
    "Interval",
    "Kurt",
    "Lambert",
    "Schema",
    "Ward",
    "beckmann_d",
    "check_range",
    "fit_models",
    "half_vector_geometry",
    "make_model",
    "normalize_params",
    "param_bounds",
    "register",
]
