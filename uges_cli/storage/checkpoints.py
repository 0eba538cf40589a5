"""Torch files: read them safely, say plainly what a bad one is, write them atomically.

Every torch file uges reads is loaded with ``weights_only=True``, so a file posing
as a checkpoint can never run code, and an unusable one is a one-line error
that says what the file is and how to go on (torch's own advice on loading it
unsafely is never shown):

* :func:`load_checkpoint` reads the training checkpoints (``train/NAME/last.pt``,
  ``checkpoints/NNNNNNN.pt``) and checks they hold uges' keys; its error says what
  the file is (empty, truncated, not a torch file, a pickle of Python objects,
  tensors without uges' keys) and that it was not loaded.
* :func:`torch_load` reads the data-collection agents' files (snapshots, the SOA
  training state); its error names the file and what torch said.
* :func:`atomic_torch_save` writes a torch file through a temporary file and a
  rename, with the same bytes for the same state.
"""

from __future__ import annotations

import pickle
import warnings
import zipfile
from pathlib import Path
from typing import Any, Sequence

from uges_cli.errors import UgesError
from uges_cli.storage.atomic import atomic_save

#: What a training checkpoint written by ``uges train`` holds.
TRAIN_KEYS = ("format", "step", "config", "learner", "sampler", "torch_rng")
#: How to go on when a training run's checkpoint is unusable.
RESTART_HINT = "use --force to start that training run again"

_ZIP_MAGIC = b"PK\x03\x04"


class CheckpointError(UgesError):
    """A checkpoint that is missing, damaged or not made by uges (exit code 1)."""


def describe_file(path: Path) -> str:
    """A few words on what ``path`` holds, judged from its first bytes (for error messages)."""
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError as exc:
        return f"unreadable ({exc.strerror})"
    if size == 0:
        return "empty (0 bytes: its write was cut short)"
    if head.startswith(_ZIP_MAGIC):
        return f"a torch file of {size} bytes that cannot be read (truncated or damaged)"
    if head[:1] == b"\x80":
        return "a pickle of Python objects, not a torch checkpoint"
    try:
        head.decode("ascii")
        return "a text file, not a torch checkpoint"
    except UnicodeDecodeError:
        return f"not a torch file ({size} bytes starting {head[:4].hex()})"


def load_checkpoint(
    path: Path,
    *,
    required: Sequence[str] = TRAIN_KEYS,
    map_location: Any = "cpu",
    hint: str = RESTART_HINT,
    what: str = "checkpoint",
) -> dict[str, Any]:
    """Load the checkpoint at ``path`` with ``weights_only=True`` and check its keys.

    Args:
        path: the ``.pt`` file.
        required: keys the caller needs (a tensors-only file lacks uges' ``config``).
        map_location: passed to ``torch.load``.
        hint: how the user can go on, appended to every error.
        what: how to call the file in the error.

    Raises:
        CheckpointError: the file is missing, not a torch file, truncated, holds
            Python objects other than tensors and plain containers (never loaded
            unsafely), or lacks a required key.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no {what} at {path}" + (f"; {hint}" if hint else ""))
    tail = f"; it was not loaded ({hint})" if hint else "; it was not loaded"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. torch's note on old pickle protocols
            state = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:
        # weights_only refused a class (or the bytes are no pickle at all): say which,
        # without torch's advice on loading it unsafely.
        kind = describe_file(path)
        if kind.startswith(("a torch file", "a pickle")):
            kind = "holds Python objects other than tensors (not written by uges)"
        else:
            kind = f"is {kind}"
        raise CheckpointError(f"{what} {path} {kind}{tail}") from None
    except Exception:  # torch raises RuntimeError, EOFError, KeyError, OSError... for a damaged file
        raise CheckpointError(f"{what} {path} is {describe_file(path)}{tail}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{what} {path} holds a {type(state).__name__}, not a uges checkpoint{tail}")
    missing = [k for k in required if k not in state]
    if missing:
        keys = ", ".join(repr(k) for k in missing)
        raise CheckpointError(f"{what} {path} has no {keys} (not written by this uges){tail}")
    return state


# --------------------------------------------------------------------------- agents' torch files

#: What ``torch.load`` raises on a truncated, corrupt or foreign file (not on a bug of ours).
UNREADABLE = (OSError, EOFError, RuntimeError, ValueError, pickle.UnpicklingError, zipfile.BadZipFile)


def torch_load(path: Path, what: str, device: str = "cpu", hint: str = "") -> Any:
    """``torch.load(path, weights_only=True)``; an unreadable file is a UgesError naming ``what``."""
    import torch

    try:
        return torch.load(path, map_location=device, weights_only=True)
    except UNREADABLE as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UgesError(f"{path} is not a readable {what} ({first[:200]}){hint}") from None


def atomic_torch_save(obj: Any, path: Path) -> None:
    """``torch.save`` through a temporary file in the same folder and a rename.

    Saved through a file object, so the zip archive's inner folder is torch's fixed
    ``archive`` rather than the random temporary name: the same state gives the
    same bytes, and the sha256 recorded with a collected dataset is reproducible.
    """
    import torch

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            torch.save(obj, f)

    atomic_save(path, write)
