"""Resolving what the user names (a library material, a measured .bsdf file, a dense
BRDF.h5, a fitted model file) into a BRDF module plus a fingerprint for caches."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from slicejax.brdf import BRDF
from slicejax.errors import InputError

__all__ = ["Source", "SourceError", "resolve", "load_source"]


class SourceError(InputError):
    """The named material or file cannot be used."""


@dataclass(frozen=True)
class Source:
    """A BRDF the tool can evaluate.

    Attributes:
        name: what to call it in reports.
        kind: "material" (library), "bsdf" (measured RGL file), "fit" (FIT.h5), "brdf"
            (a dense BRDF.h5, looked up by multilinear interpolation on its grid).
        brdf: the JAX module.
        fingerprint: sha256 of the defining file's bytes (cache key).
        path: the defining file.
    """

    name: str
    kind: str
    brdf: BRDF
    fingerprint: str
    path: str


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def resolve(material: str | None = None, bsdf: str | None = None) -> Source:
    """Build the Source for a material (a library name, a material .toml or a FIT.h5) or a
    measured .bsdf file (exactly one); errors name the value, the CLI adds its option."""
    if (material is None) == (bsdf is None):
        raise SourceError("give exactly one of a material or a measured .bsdf file")
    if bsdf is not None:
        from slicejax.io.bsdf import load_bsdf

        p = Path(bsdf)
        if not p.is_file():
            raise SourceError(f"{bsdf}: no such file")
        return Source(p.stem, "bsdf", load_bsdf(p), _sha256(p), str(p))
    from slicejax.io.materials import library

    lib = library()
    if material not in lib:
        p = Path(material)
        if p.suffix == ".toml" and p.is_file():
            from slicejax.io.materials import load_material_file

            spec = load_material_file(p)
            return Source(spec.name, "material", spec.build(), _sha256(p), str(p))
        if p.suffix == ".h5" and p.is_file():  # a fitted model (slicejax fit --out FIT.h5)
            from slicejax.io.fit_file import FitFormatError, load_fit

            try:
                brdf = load_fit(p)
            except FitFormatError as e:
                raise SourceError(str(e)) from None
            return Source(p.stem, "fit", brdf, _sha256(p), str(p))
        raise SourceError(
            f"{material!r} is not in the library; `slicejax materials` lists "
            f"{len(lib)} names"
        )
    spec = lib[material]
    return Source(spec.name, "material", spec.build(), _sha256(Path(spec.path)), str(spec.path))


def load_source(spec) -> Source:
    """The Source of anything a user names, told apart by suffix and format attribute: a
    library material or material .toml, a measured RGL .bsdf, a FIT.h5 or a dense BRDF.h5."""
    p = Path(spec)
    if p.suffix.lower() == ".bsdf":
        return resolve(bsdf=str(spec))
    if p.suffix.lower() in (".h5", ".hdf5") and p.is_file():
        from slicejax.io.fit_file import FitFormatError, input_kind

        try:
            kind = input_kind(p)
        except FitFormatError:
            kind = None
        if kind == "brdf":
            from slicejax.io.runs import RunFormatError, read_brdf
            from slicejax.render.lookup import grid_brdf

            try:
                table, grid, _ = read_brdf(p)
            except (RunFormatError, ValueError) as e:
                raise SourceError(str(e)) from None
            return Source(p.stem, "brdf", grid_brdf(table, grid), _sha256(p), str(p))
    return resolve(material=str(spec))
