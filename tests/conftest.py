"""Test configuration.

Tests run in float64 (jax_enable_x64) because many compare against independent
references (NumPy transcriptions, exact fractions, Mitsuba) with tight tolerances;
the library itself runs in float32 unless a caller enables x64.
"""

import os
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SLICEJAX_SHARED", ROOT.parent / "shared"))
RGL_DIR = SHARED / "data" / "rgl_isotropic_rgb"


def pytest_runtest_teardown(item, nextitem):
    # the suite compiles some 20,000 programs in one process: without this, XLA aborts at the
    # kernel's memory-mapping limit (slicejax.io.compiled.release_compiled)
    from slicejax.io.compiled import release_compiled

    release_compiled()
