"""Min-max normalization to [-1, 1], kept inside the expert so the stats travel with the weights.

    x_n = 2 (x - min) / (max - min) - 1          where max - min > eps
    x_n = x - (min + max) / 2                    on constant dimensions (centred, never divided by zero)
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

RANGE_EPS = 1e-6


class MinMaxNormalizer(nn.Module):
    """Per-dimension (last axis) affine map of one key to [-1, 1], with its inverse."""

    def __init__(self, stats: dict[str, np.ndarray] | int):
        super().__init__()
        if isinstance(stats, int):  # placeholder to be filled by load_state_dict
            stats = {k: np.zeros(stats, np.float32) for k in ("min", "max", "mean", "std")}
        for k in ("min", "max", "mean", "std"):
            self.register_buffer(k, torch.as_tensor(np.asarray(stats[k], dtype=np.float32)).clone())

    def _scale_offset(self) -> tuple[torch.Tensor, torch.Tensor]:
        rng = self.max - self.min
        ok = rng > RANGE_EPS
        scale = torch.where(ok, 2.0 / rng.clamp_min(RANGE_EPS), torch.ones_like(rng))
        offset = torch.where(ok, -1.0 - self.min * scale, -(self.min + self.max) / 2)
        return scale, offset

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        scale, offset = self._scale_offset()
        return x * scale + offset

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        scale, offset = self._scale_offset()
        return (x - offset) / scale

    @property
    def dim(self) -> int:
        return int(self.min.shape[0])
