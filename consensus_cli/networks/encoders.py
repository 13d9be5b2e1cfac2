"""Observation encoders, one per modality, each mapping its input to a flat embedding (B, out_dim).

All normalisation layers are GroupNorm / LayerNorm, never BatchNorm (batch statistics and an EMA of the
weights do not mix). The only randomness is the training-time random crop of ImageEncoder (torch's RNG).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = [
    "ResidualBlock2d",
    "ConvTrunk",
    "SpatialSoftmax",
    "ImageEncoder",
    "TactileEncoder",
    "PointSetEncoder",
    "MLPEncoder",
]


def _gn(n_groups: int, channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, math.gcd(int(n_groups), int(channels))), channels)


class ResidualBlock2d(nn.Module):
    """ResNet basic block with GroupNorm: relu(GN(conv(relu(GN(conv(x))))) + shortcut(x))."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1, n_groups: int = 8):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.norm1 = _gn(n_groups, out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.norm2 = _gn(n_groups, out_channels)
        self.act = nn.ReLU()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                _gn(n_groups, out_channels),
            )
        else:
            self.shortcut = nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        h = self.act(self.norm1(self.conv1(x)))
        h = self.norm2(self.conv2(h))
        return self.act(h + self.shortcut(x))


class ConvTrunk(nn.Module):
    """Small ResNet-style trunk from scratch with GroupNorm (never BatchNorm: EMA + BatchNorm hurts)."""

    def __init__(self, in_channels: int, widths: Sequence[int] = (32, 64, 128), n_groups: int = 8,
                 stem_stride: int = 1, stem_pool: int = 1):
        super().__init__()
        widths = [int(w) for w in widths]
        if not widths:
            raise ValueError("ConvTrunk needs at least one width")
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, widths[0], 3, stride=stem_stride, padding=1, bias=False),
            _gn(n_groups, widths[0]),
            nn.ReLU(),
            nn.MaxPool2d(stem_pool, ceil_mode=True) if stem_pool > 1 else nn.Identity(),
        )
        blocks = []
        prev = widths[0]
        for i, w in enumerate(widths):
            blocks.append(ResidualBlock2d(prev, w, stride=1 if i == 0 else 2, n_groups=n_groups))
            prev = w
        self.blocks = nn.Sequential(*blocks)
        self.out_channels: int = widths[-1]

    def forward(self, x: Tensor) -> Tensor:
        return self.blocks(self.stem(x))


class SpatialSoftmax(nn.Module):
    """Per-keypoint softmax over the feature map -> expected (x, y) image coordinates in [-1, 1].

    p_k(u, v) = softmax_{u,v}(z_k(u, v) / tau), keypoint k = sum_{u,v} p_k(u, v) * (x_v, y_u), where
    z = 1x1 conv of the features to num_keypoints maps. Output is (x_1, y_1, x_2, y_2, ...).
    """

    def __init__(self, in_channels: int, num_keypoints: int = 32, temperature_learnable: bool = True):
        super().__init__()
        self.num_keypoints = int(num_keypoints)
        self.proj = nn.Conv2d(in_channels, self.num_keypoints, 1)
        log_tau = torch.zeros(1)  # tau = exp(log_tau) > 0, starts at 1
        if temperature_learnable:
            self.log_temperature = nn.Parameter(log_tau)
        else:
            self.register_buffer("log_temperature", log_tau)

    @property
    def temperature(self) -> Tensor:
        return self.log_temperature.exp()

    def forward(self, feat: Tensor) -> Tensor:
        if feat.dim() != 4:
            raise ValueError(f"SpatialSoftmax expects (B, C, H, W), got {tuple(feat.shape)}")
        B, _, H, W = feat.shape
        z = self.proj(feat).flatten(2)  # (B, K, H*W)
        p = torch.softmax(z / self.temperature.to(z.dtype), dim=-1)
        ys = torch.linspace(-1.0, 1.0, H, device=feat.device, dtype=p.dtype) if H > 1 else \
            torch.zeros(1, device=feat.device, dtype=p.dtype)
        xs = torch.linspace(-1.0, 1.0, W, device=feat.device, dtype=p.dtype) if W > 1 else \
            torch.zeros(1, device=feat.device, dtype=p.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        pos = torch.stack([grid_x.reshape(-1), grid_y.reshape(-1)], dim=-1)  # (H*W, 2) as (x, y)
        kp = p @ pos  # (B, K, 2)
        return kp.reshape(B, 2 * self.num_keypoints)


class ImageEncoder(nn.Module):
    """One camera: crop -> ConvTrunk -> SpatialSoftmax keypoints -> Linear -> out_dim.

    Random crop of crop_shape in training (each sample its own offset, drawn from torch's RNG), centre
    crop in eval. Pixels in [0, 1] (uint8 is divided by 255) are mapped to [-1, 1] before the trunk.
    """

    def __init__(self, in_channels: int = 3, out_dim: int = 64, crop_shape: tuple[int, int] | None = None,
                 widths: Sequence[int] = (32, 64, 128), num_keypoints: int = 32, stem_stride: int = 2,
                 stem_pool: int = 2):
        super().__init__()
        self.in_channels = int(in_channels)
        self.crop_shape = None if crop_shape is None else (int(crop_shape[0]), int(crop_shape[1]))
        self.trunk = ConvTrunk(in_channels, widths, stem_stride=stem_stride, stem_pool=stem_pool)  # ResNet stem: /4
        self.keypoints = SpatialSoftmax(self.trunk.out_channels, num_keypoints)
        self.head = nn.Linear(2 * num_keypoints, out_dim)
        self.out_dim = int(out_dim)

    def crop(self, img: Tensor) -> Tensor:
        """Random (train) or centre (eval) crop to crop_shape; identity when crop_shape is None."""
        if self.crop_shape is None:
            return img
        ch, cw = self.crop_shape
        B, _, H, W = img.shape
        if ch > H or cw > W:
            raise ValueError(f"crop_shape {self.crop_shape} is larger than the image ({H}, {W})")
        if not self.training:
            top, left = (H - ch) // 2, (W - cw) // 2
            return img[:, :, top:top + ch, left:left + cw]
        top = torch.randint(0, H - ch + 1, (B,), device=img.device)
        left = torch.randint(0, W - cw + 1, (B,), device=img.device)
        # one slice per sample, stacked: contiguous, and on CPU 5x faster than a gather by index tensors
        return torch.stack([img[i, :, t:t + ch, l:l + cw] for i, (t, l) in enumerate(zip(top.tolist(), left.tolist()))])

    def forward(self, img: Tensor) -> Tensor:
        if img.dim() != 4 or img.shape[1] != self.in_channels:
            raise ValueError(f"ImageEncoder expects (B, {self.in_channels}, H, W), got {tuple(img.shape)}")
        if img.dtype == torch.uint8:
            img = img.float() / 255.0
        x = self.crop(img) * 2.0 - 1.0
        return self.head(self.keypoints(self.trunk(x)))


class TactileEncoder(nn.Module):
    """One tactile pad (1-channel pressure image): ConvTrunk -> [SpatialSoftmax, mean pressure] -> Linear.

    The GroupNorm trunk is nearly invariant to the overall pressure scale, so the pad's global mean
    pressure is appended to the keypoints: where (keypoints) and how much (mean) both reach the output.
    """

    def __init__(self, out_dim: int = 64, widths: Sequence[int] = (16, 32, 64), num_keypoints: int = 16):
        super().__init__()
        self.trunk = ConvTrunk(1, widths, stem_stride=1)
        self.keypoints = SpatialSoftmax(self.trunk.out_channels, num_keypoints)
        self.head = nn.Linear(2 * num_keypoints + 1, out_dim)
        self.out_dim = int(out_dim)

    def forward(self, pad: Tensor) -> Tensor:
        if pad.dim() != 4 or pad.shape[1] != 1:
            raise ValueError(f"TactileEncoder expects (B, 1, H, W), got {tuple(pad.shape)}")
        pad = pad.float()
        kp = self.keypoints(self.trunk(pad))
        mean_p = pad.mean(dim=(1, 2, 3))[:, None]
        return self.head(torch.cat([kp, mean_p], dim=-1))


class PointSetEncoder(nn.Module):
    """PointNet-style: max_p MLP(x_p) over valid points, per-point MLP = [Linear -> LayerNorm -> ReLU]*,
    then Linear -> out_dim. Masked points are ignored; a row with no valid point encodes to zeros."""

    def __init__(self, in_dim: int = 3, hidden: Sequence[int] = (64, 128, 256), out_dim: int = 64):
        super().__init__()
        layers: list[nn.Module] = []
        prev = int(in_dim)
        for h in hidden:
            layers += [nn.Linear(prev, int(h)), nn.LayerNorm(int(h)), nn.ReLU()]
            prev = int(h)
        self.point_mlp = nn.Sequential(*layers)
        self.head = nn.Linear(prev, out_dim)
        self.in_dim = int(in_dim)
        self.out_dim = int(out_dim)

    def forward(self, pts: Tensor, mask: Tensor | None = None) -> Tensor:
        if pts.dim() != 3 or pts.shape[-1] != self.in_dim:
            raise ValueError(f"PointSetEncoder expects (B, P, {self.in_dim}), got {tuple(pts.shape)}")
        if mask is None:
            return self.head(self.point_mlp(pts).max(dim=1).values)
        if mask.shape != pts.shape[:2]:
            raise ValueError(f"mask must be (B, P)={tuple(pts.shape[:2])}, got {tuple(mask.shape)}")
        mask = mask.to(torch.bool)
        # zero masked inputs first so NaN/garbage there cannot reach values or gradients
        pts = torch.where(mask[..., None], pts, torch.zeros((), dtype=pts.dtype, device=pts.device))
        f = self.point_mlp(pts)
        f = f.masked_fill(~mask[..., None], float("-inf")).max(dim=1).values
        any_valid = mask.any(dim=1, keepdim=True)
        f = torch.where(any_valid, f, torch.zeros((), dtype=f.dtype, device=f.device))
        out = self.head(f)
        return torch.where(any_valid, out, torch.zeros((), dtype=out.dtype, device=out.device))


class MLPEncoder(nn.Module):
    """MLP with LayerNorm + Mish for vectors: [Linear -> LayerNorm -> Mish]* -> Linear -> out_dim."""

    def __init__(self, in_dim: int, hidden: Sequence[int] = (128,), out_dim: int = 64):
        super().__init__()
        layers: list[nn.Module] = []
        prev = int(in_dim)
        for h in hidden:
            layers += [nn.Linear(prev, int(h)), nn.LayerNorm(int(h)), nn.Mish()]
            prev = int(h)
        layers.append(nn.Linear(prev, out_dim))
        self.net = nn.Sequential(*layers)
        self.in_dim = int(in_dim)
        self.out_dim = int(out_dim)

    def forward(self, x: Tensor) -> Tensor:
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"MLPEncoder expects (..., {self.in_dim}), got {tuple(x.shape)}")
        return self.net(x)
