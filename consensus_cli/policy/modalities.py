"""The modality registry: which observation keys a modality reads, how they are normalized, and the
encoder each sub-policy applies to its *view* of them.

Adding a modality is one class here plus ``@register_modality``; nothing else changes.

Views (the paper's figure): rgb context (whole frame) vs local (a centre crop at full resolution),
tactile coarse (4x4-pooled pad) vs fine (full 12x32), point cloud global vs local (points near the
gripper). With ``views = "init"`` every sub-policy sees the whole input (the whole frame, the full pad, every
point) and they differ only by initialisation, as in the paper's public code; so does the one sub-policy of a
K = 1 expert, and so the fusion baselines read the full-resolution pad.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from consensus_cli.data.keys import ROBOT_STATE_KEY, ROBOT_STATE_LAYOUT, key_kind
from consensus_cli.data.normalize import MinMaxNormalizer
from consensus_cli.errors import ConsensusError
from consensus_cli.networks import ImageEncoder, MLPEncoder, PointSetEncoder, TactileEncoder

MODALITIES: dict[str, "Modality"] = {}


def register_modality(cls):
    MODALITIES[cls.name] = cls()
    return cls


def get_modality(name: str) -> "Modality":
    if name not in MODALITIES:
        raise ConsensusError(f"unknown modality '{name}': choose one of {', '.join(sorted(MODALITIES))} "
                             "(join several with '+' for a fusion baseline)")
    return MODALITIES[name]


def modality_of_key(key: str) -> str | None:
    """The registered modality an observation key belongs to (None for robot_state or unknown keys)."""
    for m in MODALITIES.values():
        if m.owns(key):
            return m.name
    return None


class Modality:
    """Base class. Subclasses set `name`, `views`, and implement `owns`, `normalize`, `build_encoder`."""

    name: str = ""
    views: tuple[str, ...] = ("a", "b")
    uses_stats: bool = False  # whether min-max stats of this modality's keys are needed
    keyless: bool = False  # reads no keys of its own (the robot-state expert)
    senses_grasp: bool = False  # reads contact in the grip: silence while the gripper is closed means empty

    def owns(self, key: str) -> bool:
        return key_kind(key) == self.name

    def select_keys(self, available: Sequence[str]) -> list[str]:
        return sorted(k for k in available if self.owns(k))

    def view(self, j: int, views: str, num_subpolicies: int = 2, rule: int = 2) -> str:
        """The view sub-policy j of K = ``num_subpolicies`` sees: its own (``views`` "modality", K >= 2), or the
        whole input (``whole``) when every sub-policy sees the same (``views`` "init", or K = 1). ``rule`` 1 is
        the rule of older expert files: the first view in both of those cases."""
        if views == "init" or num_subpolicies == 1:
            return self.views[0] if rule == 1 else self.whole
        return self.views[j % len(self.views)]

    @property
    def whole(self) -> str:
        """The view that is the whole input (the first, unless a subclass says otherwise)."""
        return self.views[0]

    def normalize(self, x: Tensor, norm: MinMaxNormalizer | None) -> Tensor:
        """Raw batch (B, n_obs, ...) -> the normalized float input the encoders read."""
        raise NotImplementedError

    def unnormalize(self, x: Tensor, norm: MinMaxNormalizer | None) -> Tensor:
        """The inverse of ``normalize``, in float raw units (what the silence gate reads)."""
        return norm.unnormalize(x)

    def build_encoder(self, shape: tuple[int, ...], view: str, cfg) -> nn.Module:
        """An encoder mapping one normalized step (B, ...) (and a context dict) to (B, cfg.embed_dim)."""
        raise NotImplementedError


class _ImageView(nn.Module):
    def __init__(self, shape, view: str, cfg):
        super().__init__()
        H, W, C = shape
        self.window = None if view == "context" else ((H - H // 2) // 2, H // 2, (W - W // 2) // 2, W // 2)
        h, w = (H, W) if self.window is None else (H // 2, W // 2)
        crop = (max(1, int(round(h * cfg.crop_ratio))), max(1, int(round(w * cfg.crop_ratio))))
        self.encoder = ImageEncoder(C, cfg.embed_dim, crop_shape=crop, widths=cfg.image_widths,
                                    num_keypoints=cfg.num_keypoints)

    def forward(self, x: Tensor, ctx: dict) -> Tensor:  # x (B, C, H, W) in [0, 1]
        if self.window is not None:
            top, h, left, w = self.window
            x = x[:, :, top:top + h, left:left + w]
        return self.encoder(x)


@register_modality
class RGB(Modality):
    name = "rgb"
    views = ("context", "local")

    def normalize(self, x, norm):
        # (B, n, H, W, C) uint8 -> (B, n, C, H, W) in [0, 1]; divided in place when float() made a fresh copy
        x = x.float().div_(255.0) if x.dtype == torch.uint8 else x.float().div(255.0)
        return x.movedim(-1, -3)

    def unnormalize(self, x, norm):
        return x.movedim(-3, -1).mul(255.0)

    def build_encoder(self, shape, view, cfg):
        if len(shape) != 3 or shape[-1] != 3:
            raise ConsensusError(f"rgb keys must be (H, W, 3) uint8 images, got shape {shape}")
        return _ImageView(shape, view, cfg)


class _TactileView(nn.Module):
    def __init__(self, view: str, cfg):
        super().__init__()
        self.pool = 4 if view == "coarse" else 1
        self.encoder = TactileEncoder(cfg.embed_dim, widths=cfg.tactile_widths, num_keypoints=cfg.num_keypoints)

    def forward(self, x: Tensor, ctx: dict) -> Tensor:  # x (B, H, W) pressure in [0, 1]
        x = x.unsqueeze(1)
        if self.pool > 1:
            x = F.avg_pool2d(x, self.pool, ceil_mode=True)
        return self.encoder(x)


@register_modality
class Tactile(Modality):
    name = "tactile"
    views = ("coarse", "fine")
    whole = "fine"  # the full-resolution pad; coarse is its 4x4 pooling
    senses_grasp = True

    def normalize(self, x, norm):
        return x.float()  # pressures are already in [0, 1]

    def unnormalize(self, x, norm):
        return x

    def build_encoder(self, shape, view, cfg):
        if len(shape) != 2:
            raise ConsensusError(f"tactile keys must be (H, W) pressure images, got shape {shape}")
        return _TactileView(view, cfg)


class _PointView(nn.Module):
    def __init__(self, view: str, cfg, in_dim: int = 3):
        super().__init__()
        self.local = view == "local"
        self.radius = cfg.local_radius
        self.encoder = PointSetEncoder(in_dim, cfg.point_hidden, cfg.embed_dim)

    def forward(self, x: Tensor, ctx: dict) -> Tensor:  # x (B, P, 3) normalized; ctx has metric points and ee
        if not self.local:
            return self.encoder(x)
        d = (ctx["points_m"] - ctx["ee_pos_m"][:, None, :]).norm(dim=-1)
        return self.encoder(x, mask=d < self.radius)


@register_modality
class PointCloud(Modality):
    name = "pointcloud"
    views = ("global", "local")
    uses_stats = True

    def normalize(self, x, norm):
        return norm.normalize(x.float())

    def build_encoder(self, shape, view, cfg):
        if len(shape) != 2 or shape[-1] != 3:
            raise ConsensusError(f"pointcloud must be (P, 3), got shape {shape}")
        return _PointView(view, cfg)


class _FeatureView(nn.Module):
    def __init__(self, shape, cfg):
        super().__init__()
        self.is_set = len(shape) == 2
        self.encoder = (PointSetEncoder(shape[-1], cfg.feature_hidden, cfg.embed_dim) if self.is_set
                        else MLPEncoder(shape[-1], cfg.feature_hidden, cfg.embed_dim))

    def forward(self, x: Tensor, ctx: dict) -> Tensor:
        return self.encoder(x)


@register_modality
class Features(Modality):
    """Pre-computed features a user brings (e.g. DINO): a vector (D,) or a set of tokens (P, D)."""

    name = "features"
    views = ("full", "full")
    uses_stats = True

    def normalize(self, x, norm):
        return norm.normalize(x.float())

    def build_encoder(self, shape, view, cfg):
        if len(shape) not in (1, 2):
            raise ConsensusError(f"features keys must be (D,) vectors or (P, D) sets, got shape {shape}")
        return _FeatureView(shape, cfg)


@register_modality
class State(Modality):
    """Robot state alone (proprioception): no observation keys of its own, since robot_state joins every
    expert anyway. A state expert is the prior p(a | s) the other experts share; composing with it as
    the prior (`compose --prior`) divides out the state evidence the modality experts would otherwise
    count once each."""

    name = "state"
    views = ("full", "full")
    keyless = True

    def owns(self, key: str) -> bool:  # so select_keys finds none
        return False


def view_context(nobs: dict[str, Tensor], norms: nn.ModuleDict) -> dict[str, Tensor]:
    """Metric quantities some views need (flattened over the history like the inputs)."""
    ctx: dict[str, Tensor] = {}
    if "pointcloud" in nobs and ROBOT_STATE_KEY in nobs:
        lo, hi = ROBOT_STATE_LAYOUT["ee_pos"]
        state = norms[ROBOT_STATE_KEY].unnormalize(nobs[ROBOT_STATE_KEY])
        ctx["ee_pos_m"] = state[..., lo:hi].flatten(0, 1)
        ctx["points_m"] = norms["pointcloud"].unnormalize(nobs["pointcloud"]).flatten(0, 1)
    return ctx
