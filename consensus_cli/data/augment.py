"""Training-time augmentation of observation windows (off unless asked for).

Camera dropout: with probability p, a training window loses one of its cameras, chosen uniformly; every
frame of that camera in the window is black (all zeros), which is what a camera covered by an opaque card
or a dead camera gives. An RGB expert trained this way has seen windows where only the other camera
tells it where things are. Draws come from torch's global RNG, which the trainer seeds and saves in its
resumable state, so an augmented run is as deterministic, and as resumable, as a plain one.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from consensus_cli.data.keys import key_kind
from consensus_cli.errors import ConsensusError

__all__ = ["camera_keys", "check_camera_dropout", "drop_cameras"]


def camera_keys(keys: Sequence[str]) -> list[str]:
    """The RGB camera keys among observation keys, in their order."""
    return [k for k in keys if key_kind(k) == "rgb"]


def check_camera_dropout(p: float, cameras: Sequence[str], what: str = "--camera-dropout") -> None:
    """One clear line when camera dropout cannot apply: p outside [0, 1], or fewer than two cameras to drop from."""
    if not 0.0 <= p <= 1.0:
        raise ConsensusError(f"{what} is a probability in [0, 1], got {p}")
    if p > 0 and len(cameras) < 2:
        raise ConsensusError(f"{what} drops one camera of several, but the expert reads {len(cameras)} "
                             f"({', '.join(cameras) or 'none'}); leave it at 0 or train on a modality with two cameras")


def drop_cameras(obs: dict[str, Tensor], cameras: Sequence[str], p: float) -> tuple[dict[str, Tensor], Tensor]:
    """Black out one camera in a fraction p of the windows of a batch.

    ``obs`` maps keys to (B, n_obs, ...) tensors; the camera keys are replaced by copies (the batch the
    caller holds is not written to). Returns the new observation dict and the (B,) index of the camera
    each window lost, -1 where it kept both. Callers apply it to training batches only, never to validation.
    """
    if p <= 0:  # off: no draws either, so torch's RNG stream is that of a run without the option
        return obs, torch.full((len(next(iter(obs.values()))),), -1, dtype=torch.long)
    cameras = list(cameras)
    B = obs[cameras[0]].shape[0]
    hit = torch.rand(B) < p
    which = torch.randint(len(cameras), (B,))
    lost = torch.where(hit, which, torch.full_like(which, -1))
    if not bool(hit.any()):
        return obs, lost
    out = dict(obs)
    for c, key in enumerate(cameras):
        rows = lost == c
        if bool(rows.any()):
            x = obs[key].clone()
            x[rows.to(x.device)] = 0
            out[key] = x
    return out, lost
