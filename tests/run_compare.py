"""Pieces for comparing two run directories file by file (kill-and-resume, parallel runs)."""

from __future__ import annotations

import h5py
import numpy as np
import torch


def clean(x, root, volatile, drop_rates: bool = False):
    """``x`` without the keys in ``volatile`` (and ``*_per_s`` rates if asked), ``root`` written as <RUN>."""
    if isinstance(x, dict):
        return {k: clean(v, root, volatile, drop_rates) for k, v in x.items()
                if k not in volatile and not (drop_rates and k.endswith("_per_s"))}
    if isinstance(x, list):
        return [clean(v, root, volatile, drop_rates) for v in x]
    if isinstance(x, str):
        return x.replace(str(root), "<RUN>")
    return x


def h5_items(path):
    """Every group and dataset of an HDF5 file: name -> (array or None, attributes)."""
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            attrs = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in obj.attrs.items()}
            out[name] = (np.asarray(obj[()]) if isinstance(obj, h5py.Dataset) else None, attrs)
        f.visititems(visit)
    return out


def tensors(obj, prefix=""):
    """(path, tensor) for every tensor inside nested dicts, lists and tuples."""
    if isinstance(obj, torch.Tensor):
        yield prefix, obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from tensors(v, f"{prefix}/{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from tensors(v, f"{prefix}/{i}")
