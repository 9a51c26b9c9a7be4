"""Defaults shared by the core and the command line (no JAX import: the CLI reads them
before it loads anything heavy)."""

__all__ = ["INTERPOLATIONS", "DEFAULT_INTERP", "TRANSFORMS", "DEFAULT_TRANSFORM", "DEFAULT_TRANSFORM_REL",
           "FIT_MODELS"]

# Interpolation along slices. The default is chosen by measurement (`python -m slicejax.study
# acquisition`, studies/acquisition/results.md): on all ten Kurt library materials, at
# n = 8911 and 18,721, PCHIP gives a lower full-grid MRE than linear interpolation, for this
# method and for the Ref. [2] variant (mean over materials at 8911: 12.1 % against 17.9 %).
INTERPOLATIONS = ("linear", "pchip")
DEFAULT_INTERP = "pchip"

# Value transform of the sampler's decisions and of the reconstruction (slicejax.transform):
# kind and offset rel (a fraction of each channel's largest intersection value). Chosen by
# measurement (studies/compare/): log beats none on every simulated material; on noise-free
# data the smallest offset studied (1e-6) tuned best in 3 of 4 folds and 1e-4 is within 2-8 %
# of it, but with a device noise floor of 1e-4 of the peak 1e-6 fails (61-146 % MRE) where
# 1e-4 holds (10-32 %, studies/compare/noise_floor.txt): the offset must stay above the noise.
TRANSFORMS = ("none", "log")
DEFAULT_TRANSFORM = "log"
DEFAULT_TRANSFORM_REL = 1e-4

# The fittable models' names for the CLI's `--model` help, which must not import JAX; the
# models declare themselves (slicejax.models.fit_models()), tests/test_model_schema.py checks
# this copy against them.
FIT_MODELS = ("kurt", "ward", "ward-duer", "ward-gmd")
