"""Files written atomically: to a temporary name beside the target, then renamed over it
(``os.replace``), so an interruption leaves the old file or the new one, never a part."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["temp_beside"]


def temp_beside(path) -> tuple[Path, Path]:
    """(path, temporary path): a hidden name in the same folder (so the rename stays on one
    file system), unique per process; the folder is created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path, path.with_name(f".{path.name}.tmp{os.getpid()}")
