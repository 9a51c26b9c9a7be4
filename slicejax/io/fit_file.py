"""FIT.h5 files (a fitted model, usable as a material), their MCMC chains, and reading the
samples a fit needs from RUN.h5 / BRDF.h5 files.

FIT.h5 layout
-------------
    attributes  format = "slicejax-fit", format_version = 1, slicejax_version,
                model, lobes, shared_shape, free_gamma, gamma_deg (DEGREES),
                params (JSON: the material-file form, per channel [r, g, b]),
                loss, rms, mre_percent, iterations, converged, n_points, seed,
                residual (text: the residual's definition), plus provenance (source,
                command, ...) as JSON strings
    /parameters/names   (P,) str     the fit's parameter names
    /parameters/value   (P,) float64 physical values (γ in DEGREES)
    /parameters/stderr  (P,) float64 linearised standard errors (inf: undetermined)
    /data/directions    (N, 4) float64  the fitted direction pairs, DEGREES
    /data/values        (N, 3) float64  their values, 1/sr
    /posterior/{median, lo, hi}  (P,)  after MCMC: 50th, 16th, 84th percentiles;
                attributes chains (file name, relative to FIT.h5), nwalkers, nsteps, burn,
                seed, acceptance

Chains (`FIT.chains.h5` next to FIT.h5) use emcee's `HDFBackend` layout, so
`emcee.backends.HDFBackend(path, read_only=True).get_chain()` reads them: group `mcmc`
(datasets chain (steps, walkers, P) in the sampler's unconstrained coordinates, log_prob,
accepted; attributes version, nwalkers, ndim, iteration, has_blobs), plus group
`physical` (chain in physical units, names).

Every file is written to a temporary name in the same folder and renamed into place.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

import slicejax
from slicejax.brdf import BRDF
from slicejax.errors import FormatError
from slicejax.io.files import atomic_path
from slicejax.io.runs import decode_attrs, open_format

__all__ = [
    "FIT_FORMAT",
    "FitFile",
    "FitFormatError",
    "chains_path",
    "dense_grid",
    "input_kind",
    "load_fit",
    "read_chains",
    "read_fit",
    "read_grid_points",
    "write_chains",
    "write_fit",
]

FIT_FORMAT = "slicejax-fit"
FORMAT_VERSION = 1

RESIDUAL_TEXT = (
    "r = sqrt(cos(theta_i) cos(theta_v)) * (log(eps_c + f_model) - log(eps_c + f_data)), "
    "eps_c = 1e-3 * mean of channel c's data"
)


class FitFormatError(FormatError):
    """A file is not a readable slicejax fit; the message names the file."""


@dataclass(frozen=True)
class FitFile:
    """Contents of a FIT.h5 file.

    Attributes:
        model: model name.
        params: material-form parameters (per channel [r, g, b]).
        gamma_deg: orientation, DEGREES.
        attrs: all root attributes (JSON decoded).
        names: parameter names.
        value: physical parameter vector.
        stderr: linearised standard errors.
        directions: fitted direction pairs (N, 4), DEGREES.
        values: their values (N, 3), 1/sr.
        posterior: {"median", "lo", "hi"} arrays and attrs, or None without MCMC.
    """

    model: str
    params: dict
    gamma_deg: float
    attrs: dict
    names: tuple[str, ...]
    value: np.ndarray
    stderr: np.ndarray
    directions: np.ndarray
    values: np.ndarray
    posterior: dict | None

    @property
    def brdf(self) -> BRDF:
        """The fitted model (range-checked by `make_model`)."""
        from slicejax.models import make_model

        return make_model(self.model, self.params, self.gamma_deg)


def chains_path(fit_path) -> Path:
    """Where the MCMC chains of a FIT.h5 go: `NAME.chains.h5` in the same folder."""
    p = Path(fit_path)
    stem = p.name[:-3] if p.name.endswith(".h5") else p.name
    return p.with_name(stem + ".chains.h5")


def _attr(v):
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, str | int | float | np.integer | np.floating):
        return v
    return json.dumps(v)


def write_fit(path, result, data_dirs_deg, data_values, attrs: dict | None = None, posterior=None) -> Path:
    """Write a fit atomically.

    Args:
        path: the FIT.h5 to write.
        result: a `slicejax.fit.FitResult`.
        data_dirs_deg: (N, 4) fitted direction pairs, DEGREES.
        data_values: (N, 3) their values, 1/sr.
        attrs: provenance (source, command, holdout MRE, ...), JSON-serialisable values.
        posterior: optional `slicejax.fit.mcmc.Posterior`; its summary goes into
            /posterior (write the chains with `write_chains`).

    Returns:
        The path written.
    """
    root = {
        "format": FIT_FORMAT,
        "format_version": FORMAT_VERSION,
        "slicejax_version": slicejax.__version__,
        "model": result.model,
        "lobes": result.layout.lobes,
        "shared_shape": result.layout.shared_shape,
        "free_gamma": result.layout.free_gamma,
        "gamma_deg": float(result.gamma_deg),
        "params": result.params,
        "loss": result.loss,
        "rms": result.rms,
        "mre_percent": result.mre_percent,
        "iterations": result.iterations,
        "converged": result.converged,
        "termination": result.termination,
        "n_points": result.n_points,
        "seed": result.seed,
        "start_losses": [float(v) for v in result.start_losses],
        "residual": RESIDUAL_TEXT,
        **(attrs or {}),
    }
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            for k, v in root.items():
                f.attrs[k] = _attr(v)
            g = f.create_group("parameters")
            g.create_dataset("names", data=np.array(result.names, dtype=h5py.string_dtype()))
            g.create_dataset("value", data=np.asarray(result.x, np.float64))
            g.create_dataset("stderr", data=np.asarray(result.stderr, np.float64))
            g = f.create_group("data")
            g.create_dataset("directions", data=np.asarray(data_dirs_deg, np.float64).reshape(-1, 4),
                             compression="gzip", compression_opts=1)
            g.create_dataset("values", data=np.asarray(data_values, np.float64).reshape(-1, 3),
                             compression="gzip", compression_opts=1)
            if posterior is not None:
                g = f.create_group("posterior")
                for q in ("median", "lo", "hi"):
                    g.create_dataset(q, data=np.array([posterior.summary[n][q] for n in result.names]))
                meta = posterior.to_dict()
                meta.pop("summary")
                meta["chains"] = chains_path(path).name
                for k, v in meta.items():
                    g.attrs[k] = _attr(v)
    return Path(path)


def read_fit(path) -> FitFile:
    """Read a FIT.h5 file.

    Raises:
        FitFormatError: missing file, not HDF5, wrong format or version, missing data.
    """
    with open_format(path, FIT_FORMAT, FORMAT_VERSION, FitFormatError) as f:
        attrs = decode_attrs(f.attrs)
        try:
            names = tuple(n.decode() if isinstance(n, bytes) else str(n) for n in f["parameters/names"][...])
            value = f["parameters/value"][...]
            stderr = f["parameters/stderr"][...]
            dirs = f["data/directions"][...]
            vals = f["data/values"][...]
            model, params, gamma = attrs["model"], attrs["params"], float(attrs["gamma_deg"])
        except KeyError as e:
            raise FitFormatError(f"{path}: missing {e}") from None
        post = None
        if "posterior" in f:
            g = f["posterior"]
            post = {q: g[q][...] for q in ("median", "lo", "hi")} | {"attrs": decode_attrs(g.attrs)}
    return FitFile(model, params, gamma, attrs, names, value, stderr, dirs, vals, post)


def load_fit(path) -> BRDF:
    """The fitted model of a FIT.h5 as a `BRDF` (what a FIT.h5 named as a material evaluates).

    Raises:
        FitFormatError: unreadable file or parameters out of their model's range.
    """
    ff = read_fit(path)
    try:
        return ff.brdf
    except ValueError as e:
        raise FitFormatError(f"{path}: {e}") from None


def write_chains(path, posterior) -> Path:
    """Write MCMC chains atomically in emcee's HDFBackend layout (module docstring).

    Args:
        path: the chains file (usually `chains_path(FIT.h5)`).
        posterior: a `slicejax.fit.mcmc.Posterior`.
    """
    import emcee

    steps, walkers, ndim = posterior.chain_z.shape
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            g = f.create_group("mcmc")
            g.attrs["version"] = emcee.__version__
            g.attrs["nwalkers"] = walkers
            g.attrs["ndim"] = ndim
            g.attrs["has_blobs"] = False
            g.attrs["iteration"] = steps
            g.attrs["space"] = "unconstrained: x = lo + (hi - lo) * sigmoid(z); gamma: radians"
            g.create_dataset("accepted", data=np.asarray(posterior.accepted, np.float64))
            g.create_dataset("chain", data=posterior.chain_z, maxshape=(None, walkers, ndim), compression="gzip",
                             compression_opts=1)
            g.create_dataset("log_prob", data=posterior.log_prob, maxshape=(None, walkers), compression="gzip",
                             compression_opts=1)
            g = f.create_group("physical")
            g.create_dataset("chain", data=posterior.chain_x, compression="gzip", compression_opts=1)
            g.create_dataset("names", data=np.array(posterior.names, dtype=h5py.string_dtype()))
            g.attrs["burn"] = posterior.burn
            g.attrs["seed"] = posterior.seed
            g.attrs["units"] = "model parameters dimensionless; gamma_deg in degrees"
    return Path(path)


def read_chains(path) -> tuple[np.ndarray, tuple[str, ...], int]:
    """Physical chains of a chains file: ((steps, walkers, P), names, burn)."""
    with h5py.File(path, "r") as f:
        g = f["physical"]
        names = tuple(n.decode() if isinstance(n, bytes) else str(n) for n in g["names"][...])
        return g["chain"][...], names, int(g.attrs["burn"])


def read_grid_points(path, idx: np.ndarray) -> np.ndarray:
    """Values of a BRDF.h5 at grid indices (iθi, iθv, iφi, iφv), (n, 3) float64.

    Reads one stored (θi, θv) chunk at a time, so memory stays at one 180 × 180 × 3 slab
    however large the file (the full grid is 650 MB in float32).
    """
    idx = np.asarray(idx, int)
    out = np.empty((len(idx), 3))
    with h5py.File(path, "r") as f:
        ds = f["brdf"]
        keys = idx[:, 0] * ds.shape[1] + idx[:, 1]
        order = np.argsort(keys, kind="stable")
        bounds = np.flatnonzero(np.diff(keys[order])) + 1
        for group in np.split(order, bounds):
            i, j = idx[group[0], 0], idx[group[0], 1]
            slab = ds[i, j]
            out[group] = slab[idx[group, 2], idx[group, 3]]
    return out


def input_kind(path) -> str:
    """"run" (RUN.h5 measurement table) or "brdf" (dense BRDF.h5) by the format attribute.

    Raises:
        FitFormatError: missing file, not HDF5, or neither format.
    """
    p = Path(path)
    if not p.is_file():
        raise FitFormatError(f"{path}: no such file")
    try:
        with h5py.File(p, "r") as f:
            fmt = f.attrs.get("format")
    except OSError as e:
        raise FitFormatError(f"{path}: not an HDF5 file ({e.__class__.__name__})") from None
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    kinds = {"slicejax-run": "run", "slicejax-brdf": "brdf"}
    if fmt not in kinds:
        raise FitFormatError(
            f"{path}: format attribute is {fmt!r}; expected a measurement table ('slicejax-run') "
            "or a dense BRDF ('slicejax-brdf')"
        )
    return kinds[fmt]


def dense_grid(path):
    """The `Grid` of a BRDF.h5 (from its attributes, without reading the data)."""
    from slicejax.grid import Grid

    with h5py.File(path, "r") as f:
        attrs = decode_attrs(f.attrs)
        shape = f["brdf"].shape if "brdf" in f else None
    g = attrs.get("grid")
    grid = Grid(**g) if isinstance(g, dict) else Grid()
    if shape is None or tuple(shape) != grid.shape:
        raise FitFormatError(f"{path}: /brdf has shape {shape}, its grid attribute says {grid.shape}")
    return grid
