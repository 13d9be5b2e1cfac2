"""Expert files: one safetensors file holding an expert's EMA weights, its normalization stats (as
buffers) and metadata (format version, modality, observation keys and shapes, network config, noise
schedule, training provenance). `load_expert` rebuilds the expert from the file alone."""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch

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
    """The expert a file holds. Its metadata is checked against the expert schema (checkpoint.py) when read;
    the networks it describes are first built without memory (on torch's meta device) and compared with the
    file's tensors, so metadata that disagrees with them is refused before anything is allocated; weights
    and normalization stats must be finite."""
    tensors, meta = load_tensors(path, EXPERT_KIND, "expert file")
    try:
        cfg = ExpertConfig.from_dict(meta["config"])
    except ConsensusError as e:
        raise ConsensusError(f"expert file '{path}': config: {e}; re-train it") from None
    schedule = NoiseSchedule.from_dict(meta["schedule"])
    shapes = {k: tuple(v) for k, v in meta["obs_shapes"].items()}
    want = {k: tuple(v.shape) for k, v in _build(path, cfg, shapes, schedule, "meta").state_dict().items()}
    have = {k: tuple(v.shape) for k, v in tensors.items()}
    missing, unexpected = sorted(set(want) - set(have)), sorted(set(have) - set(want))
    if missing or unexpected:
        raise ConsensusError(f"expert file '{path}' does not match its config ({len(missing)} missing, "
                             f"{len(unexpected)} unexpected tensors, e.g. {(missing + unexpected)[:2]}); re-train it")
    wrong = [k for k in want if want[k] != have[k]]
    if wrong:
        raise ConsensusError(f"expert file '{path}' has tensors that do not fit its config ({wrong[0]}: "
                             f"{list(have[wrong[0]])} in the file, {list(want[wrong[0]])} for the config); re-train it")
    for k, v in tensors.items():
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise ConsensusError(f"expert file '{path}': tensor {k} holds non-finite values (NaN or Inf): the training "
                                 "diverged or the file was damaged; re-train it (e.g. with a lower --lr)")
    expert = _build(path, cfg, shapes, schedule, "cpu")  # as before: the same random draws as an unchecked load
    expert.load_state_dict(tensors, strict=True)
    expert.to(device).eval()
    return ExpertFile(expert=expert, path=Path(path), sha256=sha256_file(path), provenance=meta.get("provenance", {}))


def _build(path, cfg: ExpertConfig, shapes: dict, schedule: NoiseSchedule, device: str) -> ModalityExpert:
    """The expert's networks for a config the schema passed; a combination it cannot build is the file's fault."""
    try:
        with torch.device("meta") if device == "meta" else contextlib.nullcontext():
            return ModalityExpert(cfg, shapes, None, schedule)
    except ConsensusError as e:
        raise ConsensusError(f"expert file '{path}': {e}; re-train it") from None
    except (ValueError, RuntimeError, IndexError, KeyError, TypeError, ZeroDivisionError) as e:
        raise ConsensusError(f"expert file '{path}': its config cannot build an expert ({type(e).__name__}: "
                             f"{str(e).splitlines()[0][:100] if str(e) else ''}); re-train it") from None
