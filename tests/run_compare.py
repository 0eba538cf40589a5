"""Comparing two run directories file by file (kill-and-resume, parallel runs, runs of two versions).

    python tests/run_compare.py RUN_A RUN_B

prints what differs (timings, paths and ``*_per_s`` rates aside) and exits 1
when anything does, 0 when the runs are the same bit for bit.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import h5py
import numpy as np
import torch


def clean(x, root, volatile, drop_rates: bool = False):
    """``x`` without the keys in ``volatile`` (and ``*_per_s`` rates if asked), paths in ``root`` relative to it."""
    if isinstance(x, dict):
        return {k: clean(v, root, volatile, drop_rates) for k, v in x.items()
                if k not in volatile and not (drop_rates and k.endswith("_per_s"))}
    if isinstance(x, list):
        return [clean(v, root, volatile, drop_rates) for v in x]
    if isinstance(x, str):
        # A path inside the run, absolute (as older releases wrote it) or relative to the run: the same path.
        return x.replace(str(root), "<RUN>").removeprefix("<RUN>/")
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


#: Keys whose values differ between identical runs (timings, times, where the run was).
VOLATILE = {"time", "steps_per_s", "train_seconds", "checkpoint", "created", "date", "elapsed_s", "wall_s", "path",
            "run_dir", "seconds", "started", "finished", "duration_s"}


def differences(a: Path, b: Path, drop_rates: bool = False) -> list[str]:
    """What differs between run directories ``a`` and ``b`` (empty: identical up to timings and paths).

    Compares every dataset array and attribute, every checkpoint tensor (exactly),
    every metrics line, every NumPy archive (the decisions), every JSON file but the manifest, and the
    report's CSV files;
    ``drop_rates`` leaves out every ``*_per_s`` field (rates measured by another process).
    """
    problems = []
    for fa in sorted(a.rglob("*")):
        rel = fa.relative_to(a)
        fb = b / rel
        if fa.is_dir() or fa.name in (".lock", "manifest.json") or (
                rel.parts[0] == "report" and fa.suffix in (".png", ".svg", ".pdf", ".md")):
            continue
        if not fb.exists():
            problems.append(f"missing in B: {rel}")
        elif fa.suffix == ".hdf5":
            ia, ib = h5_items(fa), h5_items(fb)
            for k in set(ia) | set(ib):
                if k not in ia or k not in ib:
                    problems.append(f"{rel}:{k} in one only")
                    continue
                (xa, aa), (xb, ab) = ia[k], ib[k]
                if clean(aa, a, VOLATILE, drop_rates) != clean(ab, b, VOLATILE, drop_rates):
                    problems.append(f"{rel}:{k} attributes differ")
                if xa is not None and not (xa.dtype == xb.dtype and xa.shape == xb.shape and np.array_equal(
                        xa, xb, equal_nan=xa.dtype.kind == "f")):
                    problems.append(f"{rel}:{k} data differ")
        elif fa.suffix == ".pt":
            da = dict(tensors(torch.load(fa, weights_only=True)))
            db = dict(tensors(torch.load(fb, weights_only=True)))
            if set(da) != set(db) or any(da[k].dtype != db[k].dtype or not torch.equal(da[k], db[k]) for k in da):
                problems.append(f"{rel}: tensors differ")
        elif fa.suffix == ".jsonl":
            la, lb = ([clean(json.loads(line), r, VOLATILE, drop_rates) for line in f.read_text().splitlines() if line.strip()]
                      for f, r in ((fa, a), (fb, b)))
            if la != lb:
                problems.append(f"{rel}: lines differ")
        elif fa.suffix == ".json":
            if clean(json.loads(fa.read_text()), a, VOLATILE, drop_rates) != clean(json.loads(fb.read_text()), b,
                                                                         VOLATILE, drop_rates):
                problems.append(f"{rel}: differs")
        elif fa.suffix == ".npz":
            with np.load(fa) as za, np.load(fb) as zb:
                if set(za.files) != set(zb.files) or any(
                        za[k].dtype != zb[k].dtype or not np.array_equal(za[k], zb[k], equal_nan=za[k].dtype.kind == "f")
                        for k in za.files):
                    problems.append(f"{rel}: arrays differ")
        elif fa.suffix == ".csv" and fa.read_text() != fb.read_text():
            problems.append(f"{rel}: differs")
    extra = sorted(str(p.relative_to(b)) for p in b.rglob("*")
                   if p.is_file() and not (a / p.relative_to(b)).exists() and p.name != ".lock")
    return problems + [f"only in B: {p}" for p in extra]


def main(argv: list[str]) -> int:
    if len(argv) != 2 or not all(Path(p).is_dir() for p in argv):
        print("usage: python tests/run_compare.py RUN_A RUN_B (two run directories)", file=sys.stderr)
        return 2
    found = differences(Path(argv[0]), Path(argv[1]), drop_rates=True)
    for line in found:
        print(line)
    print(f"{len(found)} difference(s)" if found else "identical", file=sys.stderr)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
