"""Networks: observation encoders, the Q-ensembles (discrete and continuous) and the SAC actor."""

from uges_cli.nets.continuous import ActionScaler, EnsembleContinuousCritic, TanhGaussianActor
from uges_cli.nets.encoders import ConvEncoder, MLPEncoder, conv_output_shape, make_encoder
from uges_cli.nets.ensemble import (
    CPU_LOOP_MIN_ROWS,
    EnsembleQuantileCritic,
    VectorizedLinear,
    VectorizedMLP,
)
from uges_cli.nets.kernels.precision import PRECISIONS, cpu_has_fast_bf16, resolve_compute_dtype
from uges_cli.nets.sigma import ensemble_sigma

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
    "PRECISIONS",
    "cpu_has_fast_bf16",
    "resolve_compute_dtype",
    "ensemble_sigma",
]
