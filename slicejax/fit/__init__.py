"""Fitting analytic BRDF models (Kurt, Ward, Ward–Dür, Ward–GMD) to measured samples.

`fit` (Levenberg–Marquardt in Optimistix on weighted log residuals) and its named
`FitResult`; `slicejax.fit.mcmc` samples posteriors with emcee; `slicejax.fit.io` reads and
writes FIT.h5 files (a fitted model is usable as a material: `load_fit`); the CLI command
`slicejax fit` lives in `slicejax.fit.cli`. This package's core (`_fit`, the log-probability
in `mcmc`) is pure JAX; h5py and matplotlib are imported only by io and plotting functions.
"""

from ._fit import FIT_MODELS as FIT_MODELS
from ._fit import FitData as FitData
from ._fit import FitInputError as FitInputError
from ._fit import FitResult as FitResult
from ._fit import Layout as Layout
from ._fit import fit as fit
from ._fit import fit_prepared as fit_prepared
from ._fit import layout_for as layout_for
from ._fit import linearised_covariance as linearised_covariance
from ._fit import model_from_physical as model_from_physical
from ._fit import prepare_data as prepare_data
from ._fit import residuals as residuals
from ._fit import residuals_physical as residuals_physical

__all__ = [
    "FIT_MODELS",
    "FitData",
    "FitInputError",
    "FitResult",
    "Layout",
    "fit",
    "fit_prepared",
    "layout_for",
    "linearised_covariance",
    "model_from_physical",
    "prepare_data",
    "residuals",
    "residuals_physical",
]
