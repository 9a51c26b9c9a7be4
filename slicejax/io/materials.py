"""The material library: one TOML file per named material, shipped in `slicejax/data/materials/`
(the repository's `configs/materials/` links there).

A file holds

    name = "kurt-brushed-aluminium"     # must equal the file name without .toml
    model = "kurt"                      # a key of slicejax.models.MODELS
    description = "..."
    source = "..."                      # provenance: where the parameters came from
    gamma_deg = 30.0                    # optional, DEGREES, default 0
    [params]                            # per channel: a number (grey) or [r, g, b]
    kd = [0.03, 0.03, 0.035]
    [[params.lobes]]                    # kurt only, one table per lobe
    ks = 0.55
    F0 = [0.91, 0.92, 0.92]
    mx = 0.3
    my = 0.03
    alpha = 0.5

Any problem (bad TOML, unknown/missing key, wrong type, value out of range, unknown
model) raises `MaterialError` with one line naming the file, the key and what is allowed
(the checks of `slicejax.io.schema`, and the model's own for `[params]`).
Specs are built on the host; `spec.build()` gives the JAX model.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from slicejax import data
from slicejax.brdf import BRDF
from slicejax.errors import ConfigError, OneLineError
from slicejax.io import schema
from slicejax.models import MODELS, make_model, normalize_params, param_bounds

ENV_VAR = "SLICEJAX_MATERIALS"

_REQUIRED_TEXT = {
    "name": "the file name without .toml",
    "model": f"one of {', '.join(sorted(MODELS))}",
    "description": "a non-empty string",
    "source": "a non-empty string saying where the parameters came from",
}
_ALLOWED = (*_REQUIRED_TEXT, "gamma_deg", "params")


class MaterialError(ConfigError, OneLineError):
    """A material file is unreadable or invalid; the message is one line."""


@dataclass(frozen=True)
class MaterialSpec:
    """A validated library material (host side; never passed into jitted code).

    Attributes:
        name: library name, equal to the file's stem.
        model: a key of `slicejax.models.MODELS`.
        params: resolved per-channel parameters: every value a 3-tuple of floats (R, G,
            B); for "kurt" also "lobes", a list of such dicts. Treat as read-only.
        gamma_deg: orientation of the anisotropy axis from x, DEGREES.
        source: provenance of the parameters.
        description: what the material imitates.
        path: the file it was read from (None if built in code).
    """

    name: str
    model: str
    params: dict[str, Any]
    gamma_deg: float
    source: str
    description: str
    path: Path | None = None

    def build(self) -> BRDF:
        """The JAX model of this material (gamma converted to radians)."""
        return make_model(self.model, self.params, self.gamma_deg)

    def to_dict(self) -> dict[str, Any]:
        """Plain (JSON/TOML-friendly) resolved configuration, e.g. for result files."""
        params = {
            k: ([{kk: list(vv) for kk, vv in lobe.items()} for lobe in v] if k == "lobes" else list(v))
            for k, v in self.params.items()
        }
        return {
            "name": self.name,
            "model": self.model,
            "description": self.description,
            "source": self.source,
            "gamma_deg": self.gamma_deg,
            "params": params,
            "path": None if self.path is None else str(self.path),
        }


def load_material_file(path: str | os.PathLike) -> MaterialSpec:
    """Read and validate one material file.

    Args:
        path: a `.toml` file in the format of this module's docstring.

    Returns:
        The validated `MaterialSpec`.

    Raises:
        MaterialError: one line `FILE: problem`, naming the key and the allowed range.
    """
    path = Path(path)
    data = schema.read_toml(path, "a material .toml file", MaterialError)

    def fail(msg: str) -> MaterialError:
        return MaterialError(f"{path}: {msg}")

    schema.unknown_keys(str(path), data, _ALLOWED, MaterialError)
    text = {key: schema.text(str(path), data, key, what, MaterialError) for key, what in _REQUIRED_TEXT.items()}
    if data["name"] != path.stem:
        raise fail(f"name = {data['name']!r} must equal the file name {path.stem!r}")
    model = data["model"]
    if model not in MODELS:
        raise fail(f"model = {model!r} is unknown (allowed: {', '.join(sorted(MODELS))})")
    gamma = schema.in_interval(str(path), "gamma_deg", data.get("gamma_deg", 0.0), param_bounds(model)["gamma_deg"],
                               "a number of degrees", MaterialError)
    if "params" not in data:
        raise fail("missing key params (a table of the model's parameters)")
    try:
        params = normalize_params(model, data["params"], prefix="params.")
    except ValueError as e:
        raise fail(str(e)) from None
    return MaterialSpec(
        name=data["name"],
        model=model,
        params=params,
        gamma_deg=gamma,
        source=text["source"],
        description=text["description"],
        path=path,
    )


def default_dir() -> Path:
    """`$SLICEJAX_MATERIALS` if set, else the library shipped with the package."""
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env)
    return data.path("materials")


def library(dir: str | os.PathLike | None = None) -> dict[str, MaterialSpec]:
    """Every material of a directory, by name (sorted).

    Args:
        dir: directory of `*.toml` files; default `default_dir()`.

    Returns:
        `{name: MaterialSpec}` in name order.

    Raises:
        MaterialError: the directory is missing, or any file in it is invalid (a broken
            library should fail loudly, not shrink silently).
    """
    root = Path(dir) if dir is not None else default_dir()
    if not root.is_dir():
        raise MaterialError(f"{root}: material directory not found (set {ENV_VAR} or pass dir)")
    specs = [load_material_file(p) for p in sorted(root.glob("*.toml"))]
    return {s.name: s for s in sorted(specs, key=lambda s: s.name)}


__all__ = [
    "ENV_VAR",
    "MaterialError",
    "MaterialSpec",
    "default_dir",
    "library",
    "load_material_file",
]
