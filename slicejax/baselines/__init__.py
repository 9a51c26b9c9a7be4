"""Uniform-sampling baselines (paper Sec. 7.1; docs/decisions.md decision 6).

- ``schemes``: the 30 uniform schemes of H hemisphere directions and their H (H + 1) / 2
  reciprocal pairs.
- ``barycentric``: spherical triangulation, barycentric weights, sum_ab w_a w_b F[a, b].
- ``rbf``: a reciprocal RBF interpolant over direction pairs, solved through its Kronecker
  structure.
- Both interpolants are :class:`slicejax.method.Reconstruction` s (``interp(dirs)``,
  ``on_grid``, ``score``), built by name through :func:`slicejax.methods.build_method`.
- The ``slicejax baseline`` command lives in ``slicejax.cli.baseline`` (an edge module: it
  reads materials and the reference cache); the modules here are pure array code.

This package's ``__init__`` imports nothing heavy, so that building the ``slicejax`` parser
stays cheap; import the submodules you need.
"""

RBF_KERNELS = ("gaussian", "imq", "matern32")
"""Radial kernels g of the chordal distance between directions (see ``rbf``)."""
RBF_DEFAULT_KERNEL = "matern32"
RBF_DEFAULT_SHAPE = 0.3
"""Dimensionless shape: eps = shape / (mean nearest-neighbour chordal spacing of the scheme)."""
RBF_TRANSFORMS = ("none", "log")
"""What the RBF interpolates: the values, or log(f + delta) (see ``rbf.fit``)."""
RBF_DEFAULT_TRANSFORM = "log"
# Defaults chosen by measurement on the simulated Kurt library (slicejax.baselines.tune_rbf).
