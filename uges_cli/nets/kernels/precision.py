"""``--precision`` (auto | fp32 | bf16) -> the torch dtype a learner's heavy pass runs in."""

from __future__ import annotations

import functools
from pathlib import Path

import torch

__all__ = ["PRECISIONS", "cpu_has_fast_bf16", "resolve_compute_dtype"]

PRECISIONS = ("auto", "fp32", "bf16")


@functools.lru_cache(maxsize=None)
def cpu_has_fast_bf16() -> bool:
    """Whether this CPU has bfloat16 matmul instructions (AVX512-BF16 or AMX-BF16)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def resolve_compute_dtype(precision: str, device: str | torch.device) -> torch.dtype:
    """``bf16`` -> bfloat16; ``fp32`` -> float32; ``auto`` -> bfloat16 on CPUs with fast
    bf16 (:func:`cpu_has_fast_bf16`), float32 elsewhere (CUDA included: not measured there)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "bf16":
        return torch.bfloat16
    if precision == "auto" and torch.device(device).type == "cpu" and cpu_has_fast_bf16():
        return torch.bfloat16
    return torch.float32
