"""Expert files: one safetensors file holding an expert's EMA weights, its normalization stats (as
buffers) and metadata (format version, modality, observation keys and shapes, network config, noise
schedule, training provenance). `load_expert` rebuilds the expert from the file alone."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from consensus_cli.diffusion import NoiseSchedule
from consensus_cli.errors import ConsensusError
from consensus_cli.fileio import sha256_file
from consensus_cli.policy.checkpoint import EXPERT_KIND, load_tensors, save_tensors
from consensus_cli.policy.config import ExpertConfig
from consensus_cli.policy.expert import ModalityExpert


@dataclass
class ExpertFile:
    expert: ModalityExpert
    path: Path
    sha256: str
    provenance: dict = field(default_factory=dict)

    @property
    def modality(self) -> str:
        return self.expert.cfg.modality


def save_expert(path: str | os.PathLike, expert: ModalityExpert, provenance: dict) -> None:
    meta = {
        "modality": expert.cfg.modality,
        "obs_keys": expert.obs_keys,
        "config": expert.cfg.to_dict(),
        "schedule": expert.schedule.to_dict(),
        "obs_shapes": {k: list(v) for k, v in expert.obs_shapes.items()},
        "action_shape": [expert.cfg.horizon, expert.cfg.action_dim],
        "provenance": provenance,
    }
    save_tensors(path, expert.state_dict(), EXPERT_KIND, meta)


def load_expert(path: str | os.PathLike, device: str = "cpu") -> ExpertFile:
    tensors, meta = load_tensors(path, EXPERT_KIND, "expert file")
    try:
        cfg = ExpertConfig.from_dict(meta["config"])
        schedule = NoiseSchedule.from_dict(meta["schedule"])
        shapes = {k: tuple(v) for k, v in meta["obs_shapes"].items()}
    except (KeyError, TypeError, ValueError) as e:
        raise ConsensusError(f"expert file '{path}' has incomplete metadata ({e}); re-train it") from None
    expert = ModalityExpert(cfg, shapes, None, schedule)
    try:
        missing, unexpected = expert.load_state_dict(tensors, strict=False)
    except RuntimeError as e:  # a tensor of the wrong shape
        raise ConsensusError(f"expert file '{path}' has tensors that do not fit its config "
                             f"({str(e).splitlines()[-1].strip()[:100]}); re-train it") from None
    if missing or unexpected:
        raise ConsensusError(f"expert file '{path}' does not match its config ({len(missing)} missing, "
                             f"{len(unexpected)} unexpected tensors, e.g. {(missing + unexpected)[:2]}); re-train it")
    expert.to(device).eval()
    return ExpertFile(expert=expert, path=Path(path), sha256=sha256_file(path), provenance=meta.get("provenance", {}))
