"""Networks: observation encoders and the Q-ensemble."""

from uges_cli.nets.encoders import ConvEncoder, MLPEncoder, conv_output_shape, make_encoder
from uges_cli.nets.ensemble import (
    CPU_LOOP_MIN_ROWS,
    EnsembleQuantileCritic,
    VectorizedLinear,
    VectorizedMLP,
)

__all__ = [
    "ConvEncoder",
    "MLPEncoder",
    "conv_output_shape",
    "make_encoder",
    "CPU_LOOP_MIN_ROWS",
    "EnsembleQuantileCritic",
    "VectorizedLinear",
    "VectorizedMLP",
]
