"""Where a published figure or file came from: the commit of the code that produced it."""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

__all__ = ["git_commit"]


@functools.cache
def git_commit() -> str:
    """The short hash of the checkout dscrl runs from, with ``-dirty`` appended when the package's
    code (this folder) differs from that commit, or ``"unknown"`` outside a git checkout (an
    installed wheel) or without git. Read once per process: a long process (``dscrl reproduce``
    training run after run) runs the code it imported, whatever the checkout has moved on to since.
    Why ``-dirty``: a figure stamped with a bare hash must come from that commit's code; configs and
    docs are outside the package, and a run records its resolved config itself."""
    here = Path(__file__).parent
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=here, check=True, timeout=5).stdout.strip()
        if not commit:
            return "unknown"
        changed = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "."],
                                 capture_output=True, text=True, cwd=here, check=True, timeout=5).stdout.strip()
        return commit + ("-dirty" if changed else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
