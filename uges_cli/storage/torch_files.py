"""Reading and writing the agents' torch files, with one-line errors for files a user can replace."""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from uges_cli.errors import UgesError
from uges_cli.storage.atomic import atomic_save

#: What ``torch.load`` raises on a truncated, corrupt or foreign file (not on a bug of ours).
UNREADABLE = (OSError, EOFError, RuntimeError, ValueError, pickle.UnpicklingError, zipfile.BadZipFile)


def torch_load(path: Path, what: str, device: str = "cpu", hint: str = "") -> Any:
    """``torch.load(path, weights_only=True)``; an unreadable file is a UgesError naming ``what``."""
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
    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            torch.save(obj, f)

    atomic_save(path, write)
