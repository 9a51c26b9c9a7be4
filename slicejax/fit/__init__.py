"""Fitting analytic BRDF models (Kurt, Ward, Ward–Dür, Ward–GMD) to measured samples.

`fit` (Levenberg–Marquardt in Optimistix on weighted log residuals) and its named
`FitResult`; `slicejax.fit.mcmc` samples posteriors with emcee; `slicejax.io.fit_file` reads and
writes FIT.h5 files (a fitted model is usable as a material: `load_fit`); the CLI command
`slicejax fit` lives in `slicejax.cli.fit`. This package's core (`_fit`, the log-probability
in `mcmc`) is pure JAX; h5py and matplotlib are imported only by io and plotting functions.
"""

# Names resolve on first use, so the CLI can import this package's command module without
# loading JAX-heavy submodules it does not run.
from slicejax._lazy import lazy_exports

_EXPORTS = {
    "FIT_MODELS": "_fit",
    "FitData": "_fit",
    "FitInputError": "_fit",
    "FitResult": "_fit",
    "Layout": "_fit",
    "fit": "_fit",
    "fit_prepared": "_fit",
    "layout_for": "_fit",
    "linearised_covariance": "_fit",
    "model_from_physical": "_fit",
    "prepare_data": "_fit",
    "residuals": "_fit",
    "residuals_physical": "_fit",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
