"""Neural-network building blocks: the conditional 1-D U-Net noise predictor and per-modality encoders."""

from torch import nn

from consensus_cli.networks.encoders import (
    ConvTrunk,
    ImageEncoder,
    MLPEncoder,
    PointSetEncoder,
    SpatialSoftmax,
    TactileEncoder,
)
from consensus_cli.networks.unet import ConditionalUnet1D, SinusoidalStepEmbedding


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of scalar parameters in `module` (only those with requires_grad if trainable_only)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


__all__ = [
    "ConditionalUnet1D",
    "SinusoidalStepEmbedding",
    "ConvTrunk",
    "SpatialSoftmax",
    "ImageEncoder",
    "TactileEncoder",
    "PointSetEncoder",
    "MLPEncoder",
    "count_parameters",
]
