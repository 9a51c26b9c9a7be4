"""slicejax: adaptive slices for acquisition of anisotropic BRDF (Vavra & Filip 2017).

The public API, one name each (directions are [theta_i, phi_i, theta_v, phi_v] in degrees at
this surface; values in 1/sr, no cosine factor: docs/conventions.md)::

    import slicejax as sj

    src = sj.load_source("kurt-brushed-aluminium")       # or a .bsdf, FIT.h5, BRDF.h5
    rec = sj.build_method("slices", src.brdf, 8911)     # a simulated adaptive acquisition
    grid = sj.Grid(theta_step=4.0, phi_step=6.0)        # coarser than the paper's 2 deg grid
    score = rec.score(sj.reference_grid(src, grid), grid)
    print(f"MRE {score.mre:.2f} %, log-RMSE {score.log_rmse:.4f}")

Names resolve on first use, so ``import slicejax`` stays light (the CLI's help needs no JAX).
"""

from slicejax._lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS = {
    # sources and references
    "load_source": "io.sources",
    "Source": "io.sources",
    "reference_grid": "io.reference",
    "evaluate": "brdf",
    "BRDF": "brdf",
    # where to sample
    "Placement": "slices",
    "build_structure": "slices",
    "placement_for": "io.tables",
    "table_placement": "io.tables",
    "load_table": "io.tables",
    "load_placement": "io.placement_file",
    "Grid": "grid",
    "FULL_GRID": "grid",
    # the sampler (Algorithms 1 and 2)
    "Sampler": "sampling",
    "run": "sampling",
    "TransformSpec": "transform",
    # reconstruction methods and their scores
    "Reconstruction": "method",
    "Slices": "method",
    "BRDFReconstruction": "method",
    "METHODS": "methods",
    "build_method": "methods",
    "register_method": "methods",
    "Score": "metrics",
    "mre_percent": "metrics",
    "log_rmse": "metrics",
    # files
    "read_run": "io.runs",
    "read_brdf": "io.runs",
    "write_brdf": "io.runs",
}

__all__ = ["__version__", *_EXPORTS]
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
