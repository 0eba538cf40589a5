"""Networks: observation encoders, the Q-ensembles (discrete and continuous) and the SAC actor."""

from uges_cli.nets.continuous import ActionScaler, EnsembleContinuousCritic, TanhGaussianActor
from uges_cli.nets.encoders import ConvEncoder, MLPEncoder, conv_output_shape, make_encoder
from uges_cli.nets.ensemble import (
    CPU_LOOP_MIN_ROWS,
    EnsembleQuantileCritic,
    VectorizedLinear,
    VectorizedMLP,
)

__all__ = [
    "ActionScaler",
    "EnsembleContinuousCritic",
    "TanhGaussianActor",
    "ConvEncoder",
    "MLPEncoder",
    "conv_output_shape",
    "make_encoder",
    "CPU_LOOP_MIN_ROWS",
    "EnsembleQuantileCritic",
    "VectorizedLinear",
    "VectorizedMLP",
]
