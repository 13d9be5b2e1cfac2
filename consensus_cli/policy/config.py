"""Typed configuration of a modality expert; it is serialized into every expert file."""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field

from consensus_cli.data.keys import ROBOT_STATE_LAYOUT
from consensus_cli.errors import ConsensusError

FUSIONS = ("none", "concat", "moe")
VIEWS = ("modality", "init")

# Network sizes by name. "small" trains in minutes on 2 CPU cores; "paper" follows the public code
# (U-Net down dims [256, 512, 1024], ResNet-18-width trunk, 64-d embeddings); "paper-baseline" is the
# wider U-Net the paper's fusion baselines use.
NETWORK_SIZES: dict[str, dict] = {
    "tiny": dict(down_dims=(32, 64), embed_dim=32, state_embed_dim=16, image_widths=(8, 16), tactile_widths=(8, 16),
                 num_keypoints=8, point_hidden=(32, 64), feature_hidden=(64,)),
    "small": dict(down_dims=(32, 64, 128), embed_dim=64, state_embed_dim=32, image_widths=(16, 32, 64),
                  tactile_widths=(16, 32), num_keypoints=16, point_hidden=(64, 128), feature_hidden=(128,)),
    "paper": dict(down_dims=(256, 512, 1024), embed_dim=64, state_embed_dim=64, image_widths=(64, 128, 256, 512),
                  tactile_widths=(64, 128, 256, 512), num_keypoints=32, point_hidden=(64, 128, 256),
                  feature_hidden=(256, 256)),
    "paper-baseline": dict(down_dims=(512, 1024, 2048), embed_dim=64, state_embed_dim=64,
                           image_widths=(64, 128, 256, 512), tactile_widths=(64, 128, 256, 512), num_keypoints=32,
                           point_hidden=(64, 128, 256), feature_hidden=(256, 256)),
}


@dataclass
class ExpertConfig:
    """Everything needed to rebuild an expert's networks (and nothing that depends on the data)."""

    modality: str = "rgb"  # a registered modality, or several joined by '+' for the fusion baselines
    obs_keys: list[str] = field(default_factory=list)  # modality keys; robot_state is always added
    # The robot-state fields the expert reads (names of ROBOT_STATE_LAYOUT); empty: all of them. Leaving
    # out the gripper width removes a copycat cue: a policy that reads its own partial close as "closing".
    state_fields: tuple[str, ...] = ()
    num_subpolicies: int = 2  # K
    views: str = "modality"  # "modality": each sub-policy sees its own view; "init": same input, other init
    fusion: str = "none"  # baselines: "concat" (one policy on concatenated embeddings) or "moe"
    horizon: int = 16
    n_obs_steps: int = 2
    n_action_steps: int = 8
    action_dim: int = 10
    size: str = "small"
    down_dims: tuple[int, ...] = (32, 64, 128)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 64
    embed_dim: int = 64
    state_embed_dim: int = 32
    image_widths: tuple[int, ...] = (16, 32, 64)
    tactile_widths: tuple[int, ...] = (16, 32)
    num_keypoints: int = 16
    point_hidden: tuple[int, ...] = (64, 128)
    feature_hidden: tuple[int, ...] = (128,)
    crop_ratio: float = 0.9  # random crop in training, centre crop at evaluation
    local_radius: float = 0.12  # point cloud 'local' view: points within this distance (m) of the gripper

    def __post_init__(self):
        if self.fusion not in FUSIONS:
            raise ConsensusError(f"unknown fusion '{self.fusion}': choose one of {', '.join(FUSIONS)}")
        if self.views not in VIEWS:
            raise ConsensusError(f"unknown views '{self.views}': choose one of {', '.join(VIEWS)}")
        if self.num_subpolicies < 1:
            raise ConsensusError(f"an expert needs K >= 1 sub-policies, got {self.num_subpolicies}")
        if "+" in self.modality and self.fusion == "none":
            raise ConsensusError(f"modality '{self.modality}' joins several modalities: pass --fusion concat or --fusion moe")
        for name in ("down_dims", "image_widths", "tactile_widths", "point_hidden", "feature_hidden", "state_fields"):
            setattr(self, name, tuple(getattr(self, name)))
        bad = [f for f in self.state_fields if f not in ROBOT_STATE_LAYOUT]
        if bad:
            raise ConsensusError(f"unknown robot-state fields {bad}: choose from {', '.join(ROBOT_STATE_LAYOUT)}")
        if len(set(self.state_fields)) != len(self.state_fields):
            raise ConsensusError(f"robot-state fields {list(self.state_fields)} name a field twice")

    @property
    def modalities(self) -> list[str]:
        return self.modality.split("+")

    def state_index(self, state_dim: int) -> list[int]:
        """The robot-state dimensions the sub-policies read, in layout order (all when state_fields is empty)."""
        if not self.state_fields:
            return list(range(state_dim))
        idx = [i for f in ROBOT_STATE_LAYOUT if f in self.state_fields for i in range(*ROBOT_STATE_LAYOUT[f])]
        if max(idx) >= state_dim:
            raise ConsensusError(f"robot state has {state_dim} dimensions; fields {list(self.state_fields)} "
                                 f"need {max(idx) + 1}")
        return idx

    @classmethod
    def with_size(cls, size: str, **kwargs) -> "ExpertConfig":
        if size not in NETWORK_SIZES:
            raise ConsensusError(f"unknown network size '{size}': choose one of {', '.join(NETWORK_SIZES)}")
        return cls(size=size, **{**NETWORK_SIZES[size], **kwargs})

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ExpertConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ConsensusError(f"expert config has unknown fields {sorted(unknown)}: the file comes from a newer consensus")
        return cls(**d)
