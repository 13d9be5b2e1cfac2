"""Typed configuration of a modality expert; it is serialized into every expert file."""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field

from consensus_cli.data.keys import ROBOT_STATE_LAYOUT
from consensus_cli.errors import ConsensusError
from consensus_cli.schema import Bool, Float, Int, List, Obj, Str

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
    # Which view a sub-policy sees (Modality.view). 2: one sub-policy (K = 1) and views "init" see the whole
    # input (the full 12x32 pad, the whole frame, every point), as the public code's experts do. 1: the rule of
    # files written before 2026-12-24, where they saw the first view (for tactile the 4x4-pooled pad); a file
    # without the field is read as 1, so old experts rebuild the networks they were trained as.
    view_rule: int = 2

    def __post_init__(self):
        if self.fusion not in FUSIONS:
            raise ConsensusError(f"unknown fusion '{self.fusion}': choose one of {', '.join(FUSIONS)}")
        if self.views not in VIEWS:
            raise ConsensusError(f"unknown views '{self.views}': choose one of {', '.join(VIEWS)}")
        if self.view_rule not in (1, 2):
            raise ConsensusError(f"unknown view_rule {self.view_rule}: 2 (or 1, for files written before 2026-12-24)")
        if self.num_subpolicies < 1:
            raise ConsensusError(f"an expert needs K >= 1 sub-policies, got {self.num_subpolicies}")
        if "+" in self.modality and self.fusion == "none":
            raise ConsensusError(f"modality '{self.modality}' joins several modalities: set fusion to concat or moe")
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
        return cls(**{"view_rule": 1, **d})  # a config without view_rule comes from an older file


# --- the schema of a config in a file ----------------------------------------------------------------
# Every size that drives an allocation or a loop is bounded: a file's metadata builds the networks before
# its tensors are loaded. The bounds hold the "paper-baseline" widths with room to spare.
MAX_SUBPOLICIES = 16  # K
MAX_HORIZON = 256
MAX_OBS_STEPS = 32
MAX_ACTION_DIM = 64
MAX_WIDTH = 4096  # U-Net, point-set and feature MLP widths
MAX_ENCODER_WIDTH = 1024  # image and tactile trunk widths, embedding sizes
MAX_DEPTH = 6  # entries of a width list
MAX_DIFFUSION_STEPS = 1000  # schedule num_train_steps, sampler steps


def _widths(hi: int, min_len: int = 1) -> List:
    return List(Int(1, hi), min_len=min_len, max_len=MAX_DEPTH)


def _config_rules(c: dict):
    if c["n_obs_steps"] > c["horizon"]:
        return "n_obs_steps", f"{c['n_obs_steps']} exceeds the horizon {c['horizon']}"
    if c["n_action_steps"] > c["horizon"] - c["n_obs_steps"] + 1:
        return "n_action_steps", (f"{c['n_action_steps']} exceeds horizon - n_obs_steps + 1 = "
                                  f"{c['horizon'] - c['n_obs_steps'] + 1}")
    multiple = 2 ** (len(c["down_dims"]) - 1)
    if c["horizon"] % multiple:
        return "horizon", f"{c['horizon']} is not divisible by 2**(len(down_dims) - 1) = {multiple}"
    if c["kernel_size"] % 2 != 1:
        return "kernel_size", f"must be odd (it preserves the horizon), got {c['kernel_size']}"
    if len(set(c["state_fields"])) != len(c["state_fields"]):
        return "state_fields", "names a field twice"
    if "+" in c["modality"] and c["fusion"] == "none":
        return "fusion", f"must be concat or moe for the joined modality {c['modality']!r}"
    return None


_CONFIG_FIELDS = {
    "modality": Str(max_len=64, nonempty=True), "obs_keys": List(Str(max_len=64, nonempty=True), max_len=32),
    "state_fields": List(Str(choices=tuple(ROBOT_STATE_LAYOUT)), max_len=len(ROBOT_STATE_LAYOUT)),
    "num_subpolicies": Int(1, MAX_SUBPOLICIES), "views": Str(choices=VIEWS), "fusion": Str(choices=FUSIONS),
    "horizon": Int(1, MAX_HORIZON), "n_obs_steps": Int(1, MAX_OBS_STEPS), "n_action_steps": Int(1, MAX_HORIZON),
    "action_dim": Int(1, MAX_ACTION_DIM), "size": Str(max_len=32), "down_dims": _widths(MAX_WIDTH),
    "kernel_size": Int(1, 15), "n_groups": Int(1, 64), "step_embed_dim": Int(2, MAX_ENCODER_WIDTH),
    "embed_dim": Int(1, MAX_ENCODER_WIDTH), "state_embed_dim": Int(1, MAX_ENCODER_WIDTH),
    "image_widths": _widths(MAX_ENCODER_WIDTH), "tactile_widths": _widths(MAX_ENCODER_WIDTH),
    "num_keypoints": Int(1, 256), "point_hidden": _widths(MAX_WIDTH), "feature_hidden": _widths(MAX_WIDTH, 0),
    "crop_ratio": Float(0.0, 1.0, lo_open=True), "local_radius": Float(0.0, 10.0, lo_open=True),
    "view_rule": Int(1, 2),
}
# unknown keys refused: a field this consensus does not know may change the network it would rebuild
CONFIG_SCHEMA = Obj(_CONFIG_FIELDS, required=tuple(k for k in _CONFIG_FIELDS if k != "view_rule"), unknown="refuse",
                    checks=(_config_rules,))
assert set(_CONFIG_FIELDS) == {f.name for f in dataclasses.fields(ExpertConfig)}  # one field list, one schema

# the noise schedule (diffusion.NoiseSchedule): every expert file and training state carries it
SCHEDULE_SCHEMA = Obj({
    "num_train_steps": Int(1, MAX_DIFFUSION_STEPS), "beta_schedule": Str(choices=("squaredcos_cap_v2", "linear")),
    "prediction": Str(choices=("epsilon",)), "clip_sample": Bool(), "clip_range": Float(0.0, 1e6, lo_open=True),
    "variance": Str(choices=("fixed_small",)),
}, required=("num_train_steps",), unknown="refuse")
