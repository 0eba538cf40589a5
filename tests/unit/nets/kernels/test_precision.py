"""``--precision``: which dtype each setting gives, and that the bf16 pass is the fp32 math rounded to bf16."""

import pytest
import torch

from uges_cli.nets.kernels import precision
from uges_cli.nets.kernels.precision import PRECISIONS, resolve_compute_dtype


@pytest.mark.parametrize("fast", [False, True])
def test_each_setting_gives_its_dtype(monkeypatch, fast):
    monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: fast)
    assert resolve_compute_dtype("fp32", "cpu") == torch.float32
    assert resolve_compute_dtype("bf16", "cpu") == torch.bfloat16
    assert resolve_compute_dtype("auto", "cpu") == (torch.bfloat16 if fast else torch.float32)
    assert resolve_compute_dtype("auto", "cuda") == torch.float32  # bf16 on CUDA is asked for, never assumed
    with pytest.raises(ValueError, match="precision must be one of"):
        resolve_compute_dtype("fp16", "cpu")
    assert PRECISIONS == ("auto", "fp32", "bf16")


def test_bf16_matmul_is_the_plain_fp32_product_within_bf16_rounding():
    g = torch.Generator().manual_seed(0)
    x, w = torch.randn(64, 32, generator=g), torch.randn(32, 16, generator=g)
    dtype = resolve_compute_dtype("bf16", "cpu")
    plain = x @ w
    fast = (x.to(dtype) @ w.to(dtype)).float()
    # bf16 keeps 8 significant bits: each of the 32 products is off by at most ~2^-8 relative.
    bound = 2 * 2.0**-8 * (x.abs() @ w.abs()) + 1e-6
    assert fast.dtype == torch.float32 and bool(((fast - plain).abs() <= bound).all())
