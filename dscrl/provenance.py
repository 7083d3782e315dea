"""Where a published figure or file came from: the commit of the code that produced it."""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

__all__ = ["git_commit"]


@functools.cache
def git_commit() -> str:
    """The short hash of the checkout dscrl runs from, or ``"unknown"`` outside a git checkout
    (an installed wheel) or without git. Read once per process: a long process (``dscrl reproduce``
    training run after run) runs the code it imported, whatever the checkout has moved on to since."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, check=True, timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"
