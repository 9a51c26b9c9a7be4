"""Parameter schemas of the analytic models, and the registry built from them.

A model class declares its parameters in its own file, as a class attribute
`SCHEMA: ClassVar[Schema]` (name, allowed range, the fit's start range, whether one value
per lobe and whether shared across channels in a `shared_shape` fit), and registers the
names it is known by with `register(name, cls, **static)`. Everything that depends on a
model's parameters reads the schema: material validation and `make_model`
(`slicejax.models`), the fit's parameter layout and starts (`slicejax.fit`), and the lobe
padding that stacks materials into one PyTree (`pad_lobes`). Adding a model is one file in
this package (`slicejax.models` imports every module of it).

Every parameter is per RGB channel (a (3,) field, or (L, 3) for a per-lobe one); every
model also has the orientation `gamma` (radians in the model, `gamma_deg` in files).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import jax.numpy as jnp

__all__ = [
    "ALBEDO",
    "GAMMA_DEG",
    "UNIT",
    "WIDTH",
    "Interval",
    "ModelSpec",
    "Param",
    "Schema",
    "fit_models",
    "lobe_count",
    "model_spec",
    "pad_lobes",
    "register",
]


class Interval(tuple):
    """A closed or half-open range `(lo, hi)`; unpacks as a 2-tuple for optimisers.

    Attributes:
        lo_open: whether `lo` itself is excluded (roughnesses must be > 0).
        hi_open: whether `hi` itself is excluded.
    """

    def __new__(cls, lo: float, hi: float, lo_open: bool = False, hi_open: bool = False):
        self = super().__new__(cls, (float(lo), float(hi)))
        self.lo_open = lo_open
        self.hi_open = hi_open
        return self

    def __getnewargs__(self):  # pickle/copy: rebuild with the open-end flags
        return (self[0], self[1], self.lo_open, self.hi_open)

    @property
    def lo(self) -> float:
        return self[0]

    @property
    def hi(self) -> float:
        return self[1]

    def contains(self, x: float) -> bool:
        """Whether x lies in the range (False for NaN)."""
        above = x > self.lo if self.lo_open else x >= self.lo
        below = x < self.hi if self.hi_open else x <= self.hi
        return bool(above and below)

    def __str__(self) -> str:
        return f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"

    def __repr__(self) -> str:
        return f"Interval{str(self)}"


UNIT = Interval(0.0, 1.0)
"""Range of an albedo or a reflectance."""
WIDTH = Interval(0.0, 1.0, lo_open=True)
"""Range of a roughness: 0 would make the distribution a delta (0/0 in the formulas)."""
GAMMA_DEG = Interval(-180.0, 180.0)
"""Range of every model's orientation `gamma_deg`, degrees."""

ALBEDO = "albedo"
"""`Param.start` of a diffuse albedo: the fit starts it from the data (π × a low
percentile of each channel, where the darkest samples are mostly diffuse)."""


@dataclass(frozen=True)
class Param:
    """One parameter of a model (dimensionless, one value per RGB channel).

    Attributes:
        bounds: allowed range (material files, `make_model`, the fit's sigmoid transform).
        start: where the fit's random starts are drawn: `("log" | "lin", lo, hi)`, a range
            where real materials sit (not the hard bounds), or `ALBEDO`.
        typical: the first, deterministic start's value (None for an `ALBEDO`).
        lobe: one value per lobe (field shape (L, 3)); else one per model ((3,)).
        shape: part of the lobe shape: one value for all channels in a `shared_shape` fit
            (weights and albedos stay per channel).
        weight: the lobe's weight: a lobe with 0 here adds exactly 0, so `pad_lobes` pads
            with it.
    """

    bounds: Interval
    start: str | tuple[str, float, float] = ALBEDO
    typical: float | None = None
    lobe: bool = False
    shape: bool = False
    weight: bool = False

    def __post_init__(self):
        if self.start != ALBEDO:
            kind, lo, hi = self.start
            if kind not in ("log", "lin") or not lo < hi or self.typical is None:
                raise ValueError(f"start = {self.start!r} needs ('log' | 'lin', lo < hi) and a typical value")


@dataclass(frozen=True, eq=False)  # hashed by identity: it holds a dict
class Schema:
    """The parameters of a model, in the order of files, layouts and messages.

    Attributes:
        params: name -> `Param`; the model class has one field per name, plus `gamma`.
        axes: the roughnesses along and across the anisotropy axis, if any: a quarter turn
            of γ swaps them (the fit's `canonical` uses it) and their product orders the
            lobes from narrowest to widest. Without axes a fitted γ is only taken modulo 180°.
        fit: whether `slicejax.fit` offers the model.
    """

    params: Mapping[str, Param]
    axes: tuple[str, str] | None = None
    fit: bool = True

    def __post_init__(self):
        lobe = [k for k, p in self.params.items() if p.lobe]
        if any(p.weight for p in self.params.values()) != bool(lobe) or sum(
                p.weight for p in self.params.values()) > 1 or any(
                p.weight and not p.lobe for p in self.params.values()):
            raise ValueError("a schema with per-lobe parameters needs exactly one per-lobe weight")
        if self.axes is not None and not set(self.axes) <= set(self.params):
            raise ValueError(f"axes = {self.axes!r} must name two parameters")
        if "lobes" in self.params or "gamma" in self.params or "gamma_deg" in self.params:
            raise ValueError("lobes, gamma and gamma_deg are reserved names")

    @property
    def top(self) -> dict[str, Param]:
        """The parameters with one value per model (material files: top-level keys)."""
        return {k: p for k, p in self.params.items() if not p.lobe}

    @property
    def lobe(self) -> dict[str, Param]:
        """The per-lobe parameters (material files: the keys of each `lobes` table)."""
        return {k: p for k, p in self.params.items() if p.lobe}

    def bounds(self) -> dict[str, Interval]:
        """`{param: Interval}`, `gamma_deg` (degrees) last."""
        return {**{k: p.bounds for k, p in self.params.items()}, "gamma_deg": GAMMA_DEG}


@dataclass(frozen=True, eq=False)
class ModelSpec:
    """A registered model name: the class and its static constructor arguments.

    Calling it builds the model from its array fields (and `gamma`, radians).
    """

    name: str
    cls: type
    static: Mapping[str, Any] = field(default_factory=dict)

    @property
    def schema(self) -> Schema:
        return self.cls.SCHEMA

    def __call__(self, **fields):
        return self.cls(**fields, **self.static)


MODELS: dict[str, ModelSpec] = {}
"""Model name (as used in files and on the CLI) -> `ModelSpec` (callable: a constructor
taking array fields)."""


def register(name: str, cls: type, **static) -> ModelSpec:
    """Register `cls` (a `BRDF` with a `SCHEMA`) under `name`, with static fields `static`.

    Raises:
        ValueError: the name is taken by another model.
        TypeError: the class's fields are not its schema's parameters plus `gamma` and the
            static ones.
    """
    schema = getattr(cls, "SCHEMA", None)
    if not isinstance(schema, Schema):
        raise TypeError(f"{cls.__qualname__} has no SCHEMA (a slicejax.models.schema.Schema)")
    names = {f.name for f in dataclasses.fields(cls)}
    expected = {*schema.params, "gamma", *static}
    if names != expected:
        raise TypeError(f"{cls.__qualname__}'s fields {sorted(names)} are not its schema's {sorted(expected)}")
    old = MODELS.get(name)
    if old is not None and (old.cls.__module__, old.cls.__qualname__) != (cls.__module__, cls.__qualname__):
        raise ValueError(f"model name {name!r} is taken by {old.cls.__qualname__}")
    spec = MODELS[name] = ModelSpec(name, cls, dict(static))
    return spec


def model_spec(name: str) -> ModelSpec:
    """The registered model `name`.

    Raises:
        ValueError: unknown model (the message lists the known ones).
    """
    spec = MODELS.get(name) if isinstance(name, str) else None
    if spec is None:
        raise ValueError(f"model = {name!r} is unknown (allowed: {', '.join(sorted(MODELS))})")
    return spec


def fit_models() -> tuple[str, ...]:
    """Names of the registered models that `slicejax.fit` offers, in registration order."""
    return tuple(n for n, s in MODELS.items() if s.schema.fit)


def lobe_count(model) -> int:
    """Number of lobes of a model instance (0 for a model without per-lobe parameters)."""
    lobe = type(model).SCHEMA.lobe
    return int(getattr(model, next(iter(lobe))).shape[0]) if lobe else 0


def pad_lobes(model, lobes: int):
    """The model with `lobes` lobes: the missing ones are copies of the last lobe with weight
    0, so each adds exactly 0 and values stay bit-identical to the unpadded model's
    (x + 0.0 == x). A model without per-lobe parameters, or with `lobes` already, is returned
    as it is."""
    k = lobes - lobe_count(model)
    if k == 0 or not type(model).SCHEMA.lobe:
        return model
    if k < 0:
        raise ValueError(f"cannot pad a model of {lobe_count(model)} lobes to {lobes}")

    def rep(x, zero=False):
        extra = jnp.repeat(x[-1:], k, axis=0)
        return jnp.concatenate([x, jnp.zeros_like(extra) if zero else extra], axis=0)

    fields = {n: rep(getattr(model, n), p.weight) for n, p in type(model).SCHEMA.lobe.items()}
    return dataclasses.replace(model, **fields)
