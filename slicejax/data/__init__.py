"""Data shipped inside the package, so that an installed slicejax (a wheel, no checkout) has it:

* ``materials/``: the material library (one TOML file per material, :mod:`slicejax.io.materials`);
* ``placement/``: the placement tables the CLI reads by default (:mod:`slicejax.io.tables`):
  ``paper_table1.toml`` (the paper's Table 1) and ``table1.csv``, a copy of the placement
  study's result ``studies/placement-quick/table1.csv``, updated only on purpose with
  ``make placement-table`` after a study run (a study never writes here);
* ``devices/``: device profiles (:mod:`slicejax.runner.profile`).

The repository's ``configs/materials``, ``configs/devices`` and ``configs/paper_table1.toml``
are links to these, for the docs and studies that name them.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["path"]


def path(*parts: str) -> Path:
    """The filesystem path of a shipped data file or folder (slicejax is installed unzipped)."""
    return Path(str(resources.files(__name__).joinpath(*parts))).resolve()
