"""Checked-in results are rewritten on purpose only: a study whose output folder holds files
that git tracks refuses to start unless asked (``--update-checked-in``)."""

from __future__ import annotations

import subprocess
from pathlib import Path

__all__ = ["tracked_files", "refuse_checked_in"]


def tracked_files(folder) -> list[str]:
    """Files under ``folder`` that a git checkout tracks (names relative to it); [] outside a
    checkout, where the folder does not exist, or where git is not installed."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    try:
        r = subprocess.run(["git", "ls-files", "-z", "--", "."], cwd=folder, capture_output=True,
                           timeout=30, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return []
    if r.returncode != 0:
        return []
    return sorted(n for n in r.stdout.decode("utf-8", "replace").split("\0") if n)


def refuse_checked_in(folder, what: str) -> str | None:
    """One line refusing to write into a folder of checked-in results, or None when it holds
    none. ``what`` names the option that chose the folder (e.g. "--out")."""
    names = tracked_files(folder)
    if not names:
        return None
    shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
    return (f"{what} {folder}: holds checked-in results ({shown}); pass --update-checked-in to "
            "rewrite them on purpose, or give another --out")
