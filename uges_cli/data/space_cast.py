"""When a dataset's space differs from the env's only by a cast that loses nothing.

A dataset recorded with float32 observations fits an env whose observations are
float64 (same shape and bounds): every float32 value is a float64 value. The same
for integers into a wider integer, or into a float that holds them exactly (uint8
pixels as float32). The other way round (float64 into float32, a float into an
integer, int64 into float64 without bounds that keep it exact) would change values,
and is refused with the reason.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

#: Bits of the significand of each float: integers up to 2**bits are exact in it.
_FLOAT_BITS = {np.dtype(np.float16): 11, np.dtype(np.float32): 24, np.dtype(np.float64): 53}


def lossless_dtype(src: Any, dst: Any, low: Any = None, high: Any = None) -> bool:
    """Whether every value of dtype ``src`` (within ``low``..``high`` when given) is exactly a ``dst`` value."""
    src, dst = np.dtype(src), np.dtype(dst)
    if src == dst:
        return True
    if src.kind == "b":
        return dst.kind in "biuf"
    if src.kind == "f":
        return dst.kind == "f" and dst.itemsize >= src.itemsize
    if src.kind in "iu":
        if dst.kind in "iu":
            return bool(np.can_cast(src, dst, casting="safe"))
        if dst.kind == "f":
            bits = _FLOAT_BITS.get(dst)
            if bits is None:
                return False
            info = np.iinfo(src)
            lo, hi = info.min, info.max
            if low is not None and high is not None:  # bounds that keep the values small enough
                lo = max(lo, float(np.min(low))) if np.all(np.isfinite(low)) else lo
                hi = min(hi, float(np.max(high))) if np.all(np.isfinite(high)) else hi
            return max(abs(int(lo)), abs(int(hi))) <= 2**bits
    return False


def _same_bounds(mine: gym.spaces.Box, theirs: gym.spaces.Box) -> bool:
    """The env's bounds, rounded to the dataset's dtype, are the dataset's (float32 0.4 is float64 0.4's)."""
    with np.errstate(over="ignore", invalid="ignore"):
        lo = np.asarray(theirs.low).astype(mine.dtype)
        hi = np.asarray(theirs.high).astype(mine.dtype)
    return bool(np.array_equal(lo, mine.low) and np.array_equal(hi, mine.high))


def cast_reason(mine: gym.Space, theirs: gym.Space) -> str | None:
    """None when data of space ``mine`` is, value for value, data of space ``theirs``; else why not.

    Equal spaces, or the same kind, shape (and bounds, ``n``, ``nvec``) with a dtype
    that widens losslessly (:func:`lossless_dtype`).
    """
    if mine == theirs:
        return None
    if type(mine) is not type(theirs):
        return f"a {type(mine).__name__} space is not a {type(theirs).__name__} space"
    if mine.shape != theirs.shape:
        return f"shape {mine.shape} is not {theirs.shape}"
    if isinstance(mine, gym.spaces.Box):
        if not _same_bounds(mine, theirs):
            return "the bounds differ"
    elif isinstance(mine, gym.spaces.Discrete):
        if int(mine.n) != int(theirs.n) or int(mine.start) != int(theirs.start):
            return f"Discrete({mine.n}, start={mine.start}) is not Discrete({theirs.n}, start={theirs.start})"
    elif isinstance(mine, gym.spaces.MultiDiscrete):
        if not np.array_equal(mine.nvec, theirs.nvec):
            return f"nvec {mine.nvec.tolist()} is not {theirs.nvec.tolist()}"
    elif not isinstance(mine, gym.spaces.MultiBinary):
        return "only array spaces are cast"
    if np.dtype(mine.dtype) == np.dtype(theirs.dtype):
        return "they differ"  # same dtype, shape and bounds, yet not equal: nothing a cast changes
    low = getattr(mine, "low", None)
    high = getattr(mine, "high", None)
    if isinstance(mine, gym.spaces.Discrete):
        low, high = np.array([mine.start]), np.array([mine.start + mine.n - 1])
    elif isinstance(mine, gym.spaces.MultiDiscrete):
        low, high = np.zeros_like(mine.nvec), mine.nvec - 1
    if not lossless_dtype(mine.dtype, theirs.dtype, low, high):
        return f"{np.dtype(mine.dtype)} -> {np.dtype(theirs.dtype)} would lose information"
    return None


def needs_cast(mine: gym.Space, theirs: gym.Space) -> bool:
    """Whether ``mine`` fits ``theirs`` through a lossless cast (not equal, but :func:`cast_reason` is None)."""
    return mine != theirs and cast_reason(mine, theirs) is None


def cast_to(values: Any, space: gym.Space) -> np.ndarray:
    """``values`` as ``space``'s dtype (only called where :func:`cast_reason` allowed it)."""
    return np.asarray(values).astype(space.dtype, copy=False)
