"""Safe, atomic checkpoint files and the random states a faithful resume restores.

Every weight or checkpoint file dscrl writes goes through :func:`save_atomic`: the object is
written to a temporary file beside the target, flushed and fsynced, the previous file is kept as
``<name>.prev<suffix>``, and the new one takes the target's name with :func:`os.replace` (atomic on
POSIX and Windows). A kill or a full disk at any moment leaves either the old file or the new one,
never a truncated one.

Every file a user can hand to dscrl is read by :func:`load_file` with ``torch.load(weights_only=True)``:
tensors, numbers, strings and plain containers only, so a crafted pickle cannot run code. A
checkpoint that fails to load (truncated by an older writer, corrupted on disk) falls back to its
``.prev`` copy with a warning (:func:`load_checkpoint`).

>>> import tempfile, torch
>>> from pathlib import Path
>>> folder = Path(tempfile.mkdtemp())
>>> save_atomic({"step": 1, "w": torch.ones(2)}, folder / "checkpoint.pt")
>>> save_atomic({"step": 2, "w": torch.ones(2)}, folder / "checkpoint.pt")
>>> load_checkpoint(folder / "checkpoint.pt")["step"], load_file(folder / "checkpoint.prev.pt")["step"]
(2, 1)
"""

from __future__ import annotations

import os
import pickle
import random
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch


class CheckpointError(RuntimeError):
    """A checkpoint or weight file that cannot be used: missing, unsafe, corrupt or of another run."""


def previous_path(path: Path) -> Path:
    """Where :func:`save_atomic` keeps the file that ``path`` replaced (``checkpoint.prev.pt``)."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def save_atomic(obj, path, keep_previous: bool = True, writer=None) -> None:
    """``torch.save(obj)`` to ``path`` atomically: temporary file, fsync, :func:`os.replace`.
    (``writer(obj, handle)`` writes something else the same way, e.g. bytes: ``lambda b, h: h.write(b)``.)

    With ``keep_previous`` the file being replaced is kept as :func:`previous_path` (by a hard link
    where the file system allows it, so that at every moment at least one complete copy exists).
    On any error (disk full, interrupted) the temporary file is removed and ``path`` is unchanged.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as out:
            (writer or torch.save)(obj, out)
            out.flush()
            os.fsync(out.fileno())
        if keep_previous and path.exists():
            previous = previous_path(path)
            staged = previous.with_name(previous.name + ".tmp")
            if staged.exists():
                staged.unlink()
            try:
                os.link(path, staged)
            except OSError:  # no hard links here: a copy does the same
                staged.write_bytes(path.read_bytes())
            os.replace(staged, previous)
        os.replace(temporary, path)
        _fsync_folder(path.parent)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # not supported (Windows): the rename is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def load_file(path, what: str = "checkpoint"):
    """``torch.load(path, weights_only=True, map_location="cpu")`` with one clear error per problem.

    Raises :class:`CheckpointError` when the file is missing, is a folder, holds objects other than
    tensors and plain containers (a pickle that could run code: refused, never executed), or is
    not a torch file at all (truncated, corrupted). ``path`` may also be a binary file object.
    """
    path = path if hasattr(path, "read") else Path(path)
    if isinstance(path, Path) and not path.exists():
        raise CheckpointError(f"{what} {path} does not exist")
    if isinstance(path, Path) and path.is_dir():
        raise CheckpointError(f"{what} {path} is a folder, not a file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as unsafe:
        first = str(unsafe).strip().splitlines()[0] if str(unsafe).strip() else type(unsafe).__name__
        raise CheckpointError(f"refusing to load {what} {path}: it holds objects other than tensors, numbers, "
                              f"strings and plain containers, which could run code when loaded ({first})") from None
    except (EOFError, RuntimeError, OSError, ValueError, KeyError) as broken:
        raise CheckpointError(f"{what} {path} is not a readable torch file (truncated or corrupt: "
                              f"{type(broken).__name__}: {broken})") from None


def load_checkpoint(path, what: str = "checkpoint"):
    """:func:`load_file`, falling back to the :func:`previous_path` copy with a warning when the
    latest file is corrupt or missing. Refusals of unsafe content are never bypassed."""
    path = Path(path)
    previous = previous_path(path)
    try:
        return load_file(path, what)
    except CheckpointError as problem:
        if "refusing" in str(problem) or not previous.exists():
            raise
        warnings.warn(f"{problem}; using the previous {what} {previous}", stacklevel=2)
        return load_file(previous, what)


def state_dict_from(path, key: str, what: str = "weights") -> dict:
    """The ``key`` entry of a saved file (a run's checkpoint, ``control_random_goals.pt``), or the
    file itself when it is a bare state_dict (``planner_best.pt``, ``planner_phi.pt``)."""
    state = load_file(path, what)
    if not isinstance(state, dict):
        raise CheckpointError(f"{what} {path} holds a {type(state).__name__}, not a dict of weights")
    if key in state and isinstance(state[key], dict):
        return state[key]
    if key == "planner" and "actor" not in state and all(isinstance(v, torch.Tensor) for v in state.values()):
        return state
    raise CheckpointError(f"{what} {path} holds no {key!r} weights (keys: {sorted(map(str, state))[:6]})")


# ----------------------------------------------------------------------------- random states
def random_states() -> dict:
    """Python's, numpy's and torch's global random states, in a form ``weights_only`` loads."""
    version, internal, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {"python": {"version": version, "internal": list(internal), "gauss": gauss},
            "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached": float(cached)},
            "torch": torch.get_rng_state()}


def set_random_states(states: dict) -> None:
    """Restore what :func:`random_states` returned."""
    python = states["python"]
    random.setstate((python["version"], tuple(python["internal"]), python["gauss"]))
    numpy = states["numpy"]
    np.random.set_state((numpy["kind"], numpy["keys"].numpy().astype(np.uint32), numpy["pos"],
                         numpy["has_gauss"], numpy["cached"]))
    torch.set_rng_state(states["torch"])
