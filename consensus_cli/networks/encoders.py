"""Observation encoders, one per modality, each mapping its input to a flat embedding (B, out_dim).

All normalisation layers are GroupNorm / LayerNorm, never BatchNorm (batch statistics and an EMA of the
weights do not mix). The only randomness is the training-time random crop of ImageEncoder (torch's RNG).

Fast path (the default ``forward``): the image stem runs channels-last (mkldnn's faster layout for a 3-channel
conv and its max-pool on CPU), every ReLU is in place, and the stem applies its ReLU after the max-pool (max and
ReLU commute, so values and gradients are the same, on a map four times smaller). The random crop copies each
sample's window into one buffer in the stem's layout and maps it to [-1, 1] in place. ``reference_forward`` keeps
the plain path the fast one was measured against (NCHW, the stem's ReLU before the pool, crops stacked); tests
compare the two, and ``plain_path(module)`` switches a whole expert to it.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "ResidualBlock2d",
    "ConvTrunk",
    "SpatialSoftmax",
    "ImageEncoder",
    "TactileEncoder",
    "PointSetEncoder",
    "MLPEncoder",
    "reference_forward",
    "plain_path",
]

CHANNELS_LAST = torch.channels_last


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
        # in-place ReLUs: GroupNorm's backward reads its input, not its output, and the sum is a fresh tensor
        h = F.relu(self.norm1(self.conv1(x)), inplace=True)
        h = self.norm2(self.conv2(h))
        return F.relu(h + self.shortcut(x), inplace=True)

    def reference_forward(self, x: Tensor) -> Tensor:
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

    # The layouts the fast path runs its stem and its blocks in (an encoder sets its own; the class defaults let
    # a benchmark compare). Measured in the RGB expert's training step (batch 32, 1 thread): a channels-last stem
    # (3 input channels, the largest map) +9% samples/s; channels-last blocks +-0 (rgb) and -20% (tactile).
    stem_memory_format: torch.memory_format = torch.contiguous_format
    memory_format: torch.memory_format = torch.contiguous_format

    def forward(self, x: Tensor) -> Tensor:
        """The stem's ReLU after its max-pool: relu(maxpool(h)) == maxpool(relu(h)), gradients too (a pooling
        window's maximum is the one its ReLU passes; where all are <= 0 the ReLU passes no gradient)."""
        conv, norm, _, pool = self.stem
        h = norm(conv(x.contiguous(memory_format=self.stem_memory_format)))
        if not isinstance(pool, nn.Identity):
            h = pool(h)
        h = F.relu(h, inplace=True).contiguous(memory_format=self.memory_format)
        return self.blocks(h)

    def reference_forward(self, x: Tensor) -> Tensor:
        """The plain path: the stem as its Sequential, NCHW."""
        h = self.stem(x.contiguous())
        for block in self.blocks:
            h = block.reference_forward(h)
        return h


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

    reference = False  # forward takes the plain path (plain_path() sets it per instance)
    draw_rows: tuple[int, int, int] | None = None  # under data parallelism: see drawing_rows

    def __init__(self, in_channels: int = 3, out_dim: int = 64, crop_shape: tuple[int, int] | None = None,
                 widths: Sequence[int] = (32, 64, 128), num_keypoints: int = 32, stem_stride: int = 2,
                 stem_pool: int = 2):
        super().__init__()
        self.in_channels = int(in_channels)
        self.crop_shape = None if crop_shape is None else (int(crop_shape[0]), int(crop_shape[1]))
        self.trunk = ConvTrunk(in_channels, widths, stem_stride=stem_stride, stem_pool=stem_pool)  # ResNet stem: /4
        self.trunk.stem_memory_format = CHANNELS_LAST  # the faster layout for a 3-channel stem (see ConvTrunk)
        self.keypoints = SpatialSoftmax(self.trunk.out_channels, num_keypoints)
        self.head = nn.Linear(2 * num_keypoints, out_dim)
        self.out_dim = int(out_dim)

    def _offsets(self, img: Tensor) -> tuple[list[int], list[int]] | None:
        """Per-sample (top, left) of the crop: drawn from torch's RNG in training (top for every sample, then
        left), the centre in eval; None when there is no crop."""
        if self.crop_shape is None:
            return None
        ch, cw = self.crop_shape
        B, _, H, W = img.shape
        if ch > H or cw > W:
            raise ValueError(f"crop_shape {self.crop_shape} is larger than the image ({H}, {W})")
        if not self.training:
            return [(H - ch) // 2] * B, [(W - cw) // 2] * B
        n, keep = B, slice(None)
        if self.draw_rows is not None:  # draw for the global batch, as one process does, and keep this rank's rows
            start, stop, total = self.draw_rows
            per = B // (stop - start)  # images per window (the observation steps)
            n, keep = total * per, slice(start * per, stop * per)
        top = torch.randint(0, H - ch + 1, (n,), device=img.device)[keep]
        left = torch.randint(0, W - cw + 1, (n,), device=img.device)[keep]
        return top.tolist(), left.tolist()

    def crop(self, img: Tensor) -> Tensor:
        """Random (train) or centre (eval) crop to crop_shape; identity when crop_shape is None."""
        offsets = self._offsets(img)
        if offsets is None:
            return img
        ch, cw = self.crop_shape
        if not self.training:
            top, left = offsets[0][0], offsets[1][0]
            return img[:, :, top:top + ch, left:left + cw]
        # one slice per sample, stacked: contiguous, and on CPU 5x faster than a gather by index tensors
        return torch.stack([img[i, :, t:t + ch, l:l + cw] for i, (t, l) in enumerate(zip(*offsets))])

    def _crop_to_unit(self, img: Tensor) -> Tensor:
        """crop(img) * 2 - 1 in the stem's layout: each sample's window copied into one buffer (a gather by index
        tensors measured 3x slower on CPU, the stacked slices of crop() as fast), then mapped to [-1, 1] in place.
        Same draws as crop(), so the fast and the plain path see the same pixels."""
        offsets = self._offsets(img)
        fmt = self.trunk.stem_memory_format
        if offsets is None:
            return img.contiguous(memory_format=fmt) * 2.0 - 1.0
        ch, cw = self.crop_shape
        if not self.training:
            top, left = offsets[0][0], offsets[1][0]
            return img[:, :, top:top + ch, left:left + cw].contiguous(memory_format=fmt) * 2.0 - 1.0
        B, C = img.shape[:2]
        out = torch.empty((B, C, ch, cw), dtype=img.dtype, device=img.device, memory_format=fmt)
        for i, (t, l) in enumerate(zip(*offsets)):
            out[i].copy_(img[i, :, t:t + ch, l:l + cw])
        return out.mul_(2.0).sub_(1.0)

    def _check(self, img: Tensor) -> Tensor:
        if img.dim() != 4 or img.shape[1] != self.in_channels:
            raise ValueError(f"ImageEncoder expects (B, {self.in_channels}, H, W), got {tuple(img.shape)}")
        return img.float() / 255.0 if img.dtype == torch.uint8 else img

    def forward(self, img: Tensor) -> Tensor:
        if self.reference:
            return self.reference_forward(img)
        x = self._crop_to_unit(self._check(img))
        return self.head(self.keypoints(self.trunk(x)))

    def reference_forward(self, img: Tensor) -> Tensor:
        """The plain path (see the module's docstring): same crops for the same RNG state, same values."""
        x = self.crop(self._check(img)) * 2.0 - 1.0
        return self.head(self.keypoints(self.trunk.reference_forward(x)))


class TactileEncoder(nn.Module):
    """One tactile pad (1-channel pressure image): ConvTrunk -> [SpatialSoftmax, mean pressure] -> Linear.

    The GroupNorm trunk is nearly invariant to the overall pressure scale, so the pad's global mean
    pressure is appended to the keypoints: where (keypoints) and how much (mean) both reach the output.
    """

    reference = False  # forward takes the plain path (plain_path() sets it per instance)

    def __init__(self, out_dim: int = 64, widths: Sequence[int] = (16, 32, 64), num_keypoints: int = 16):
        super().__init__()
        self.trunk = ConvTrunk(1, widths, stem_stride=1)
        self.keypoints = SpatialSoftmax(self.trunk.out_channels, num_keypoints)
        self.head = nn.Linear(2 * num_keypoints + 1, out_dim)
        self.out_dim = int(out_dim)

    def forward(self, pad: Tensor) -> Tensor:
        return self._forward(pad, self.trunk.reference_forward if self.reference else self.trunk)

    def reference_forward(self, pad: Tensor) -> Tensor:
        """The plain path (see the module's docstring)."""
        return self._forward(pad, self.trunk.reference_forward)

    def _forward(self, pad: Tensor, trunk) -> Tensor:
        if pad.dim() != 4 or pad.shape[1] != 1:
            raise ValueError(f"TactileEncoder expects (B, 1, H, W), got {tuple(pad.shape)}")
        pad = pad.float()
        kp = self.keypoints(trunk(pad))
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


def reference_forward(encoder: nn.Module, x: Tensor) -> Tensor:
    """An ImageEncoder's or TactileEncoder's plain path (any other encoder's forward): the reference the fast
    default path is tested against."""
    ref = getattr(encoder, "reference_forward", None)
    return ref(x) if ref is not None and isinstance(encoder, (ImageEncoder, TactileEncoder)) else encoder(x)


@contextmanager
def plain_path(module: nn.Module):
    """Within the block, every ImageEncoder / TactileEncoder inside ``module`` runs its plain reference path."""
    encs = [m for m in module.modules() if isinstance(m, (ImageEncoder, TactileEncoder))]
    was = [e.reference for e in encs]
    for e in encs:
        e.reference = True
    try:
        yield module
    finally:
        for e, w in zip(encs, was):
            e.reference = w


@contextlib.contextmanager
def drawing_rows(module: nn.Module, rows: tuple[int, int, int] | None):
    """Within the block, every ImageEncoder in ``module`` draws its training crops for a global batch of
    ``rows`` = (start, stop, total) windows and keeps rows [start, stop): under data parallelism each
    process then consumes torch's RNG, and crops its windows, exactly as one process training on the global
    batch does. ``rows`` None: no change."""
    encoders = [m for m in module.modules() if isinstance(m, ImageEncoder)] if rows is not None else []
    for m in encoders:
        m.draw_rows = tuple(rows)
    try:
        yield
    finally:
        for m in encoders:
            m.draw_rows = None
