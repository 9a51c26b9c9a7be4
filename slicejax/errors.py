"""Error base shared by the edges (configuration and file readers)."""

from __future__ import annotations

__all__ = ["OneLineError"]


class OneLineError(ValueError):
    """Bad input whose message is one line, whatever a wrapped parser message looked like:
    the CLIs print it as a single error line (exit status 2)."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))
