"""Training-time augmentation of observation windows (off unless asked for).

Camera dropout: with probability p, a training window loses one of its cameras, chosen uniformly; every
frame of that camera in the window is black (all zeros), which is what a camera covered by an opaque card
or a dead camera gives. An RGB expert trained this way has seen windows where only the other camera
tells it where things are.

Tactile noise: every taxel of every frame of a window gets Gaussian noise N(0, s^2), with s drawn per window
uniformly from [0, sigma], so the expert sees pads from noise-free to a full noise floor. Simulated pads read
exactly zero until contact, where a real pad reads its noise floor. A tactile encoder (GroupNorm, nearly
scale-free) trained on exact zeros reads a faint noise as if it were a touch; trained this way it learns
that noise is not contact. The noise is added in the expert's input space (pressures in [0, 1]) and clipped
to that range, as the sensor (and the `tactile-noise` robustness condition) gives it: a pad reads no negative
pressure, so a noise floor on a silent pad is rectified (mean about 0.4 s, half its taxels at zero). Mean-zero
noise is a different pattern once an encoder normalizes its input: a concatenation baseline trained with it
(run 12 in the README) still failed under the clipped condition (5/30).

Draws come from torch's global RNG, which the trainer seeds and saves in its resumable state, so an
augmented run is as deterministic, and as resumable, as a plain one.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from consensus_cli.data.keys import key_kind
from consensus_cli.errors import ConsensusError

__all__ = ["camera_keys", "tactile_keys", "check_camera_dropout", "check_tactile_noise", "drop_cameras",
           "add_tactile_noise", "augmented_keys", "augment_training"]


def camera_keys(keys: Sequence[str]) -> list[str]:
    """The RGB camera keys among observation keys, in their order."""
    return [k for k in keys if key_kind(k) == "rgb"]


def tactile_keys(keys: Sequence[str]) -> list[str]:
    """The tactile pad keys among observation keys, in their order."""
    return [k for k in keys if key_kind(k) == "tactile"]


def check_camera_dropout(p: float, cameras: Sequence[str], what: str = "--camera-dropout") -> None:
    """One clear line when camera dropout cannot apply: p outside [0, 1], or fewer than two cameras to drop from."""
    if not 0.0 <= p <= 1.0:
        raise ConsensusError(f"{what} is a probability in [0, 1], got {p}")
    if p > 0 and len(cameras) < 2:
        raise ConsensusError(f"{what} drops one camera of several, but the expert reads {len(cameras)} "
                             f"({', '.join(cameras) or 'none'}); leave it at 0 or train on a modality with two cameras")


def _drawn(draw, B: int, rows: tuple[int, int, int] | None) -> Tensor:
    """draw(n) for this batch's B windows; with ``rows`` = (start, stop, total) (this process's rows of a global
    batch, under data parallelism) the draw is made for all ``total`` windows and rows [start, stop) are kept,
    so that every process consumes torch's RNG as one process training on the global batch does."""
    if rows is None:
        return draw(B)
    start, stop, total = rows
    if stop - start != B:
        raise ValueError(f"rows {start}..{stop} of {total} do not match a batch of {B}")
    return draw(total)[start:stop]


def drop_cameras(obs: dict[str, Tensor], cameras: Sequence[str], p: float,
                 rows: tuple[int, int, int] | None = None) -> tuple[dict[str, Tensor], Tensor]:
    """Black out one camera in a fraction p of the windows of a batch.

    ``obs`` maps keys to (B, n_obs, ...) tensors; the camera keys are replaced by copies (the batch the
    caller holds is not written to). Returns the new observation dict and the (B,) index of the camera
    each window lost, -1 where it kept both. Callers apply it to training batches only, never to validation.
    ``rows``: see _drawn.
    """
    if p <= 0:  # off: no draws either, so torch's RNG stream is that of a run without the option
        return obs, torch.full((len(next(iter(obs.values()))),), -1, dtype=torch.long)
    cameras = list(cameras)
    B = obs[cameras[0]].shape[0]
    hit = _drawn(torch.rand, B, rows) < p
    which = _drawn(lambda n: torch.randint(len(cameras), (n,)), B, rows)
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


def check_tactile_noise(sigma: float, pads: Sequence[str], what: str = "--tactile-noise") -> None:
    """One clear line when tactile noise cannot apply: sigma negative or not finite, or no pad to add it to."""
    if not (sigma >= 0 and sigma < float("inf")):
        raise ConsensusError(f"{what} is a noise level >= 0 (pressures are in [0, 1]), got {sigma}")
    if sigma > 0 and not pads:
        raise ConsensusError(f"{what} adds noise to tactile pads, but the expert reads none; leave it at 0 "
                             f"or train a tactile modality")


def add_tactile_noise(obs: dict[str, Tensor], pads: Sequence[str], sigma: float,
                      rows: tuple[int, int, int] | None = None) -> dict[str, Tensor]:
    """Gaussian noise on every tactile pad of a batch, its level drawn per window from U(0, sigma), clipped
    to the pads' range [0, 1].

    ``obs`` maps keys to (B, n_obs, H, W) tensors; the pad keys are replaced by noisy copies (the caller's
    batch is not written to). Training batches only, never validation. ``rows``: see _drawn.
    """
    if sigma <= 0 or not pads:  # off: no draws, so torch's RNG stream is that of a run without the option
        return obs
    B = obs[pads[0]].shape[0]
    level = _drawn(torch.rand, B, rows) * sigma
    out = dict(obs)
    for key in pads:
        x = obs[key].float()
        scale = level.to(x.device).reshape(B, *([1] * (x.dim() - 1)))
        noise = _drawn(lambda n: torch.randn((n, *x.shape[1:])), B, rows)
        out[key] = (x + scale * noise.to(x.device)).clamp_(0.0, 1.0)
    return out


def augmented_keys(keys: Sequence[str], camera_dropout: float = 0.0,
                   tactile_noise: float = 0.0) -> tuple[list[str], list[str]]:
    """The (cameras, pads) among a trainer's observation keys, after one clear line if either augmentation
    cannot apply to them (check_camera_dropout, check_tactile_noise)."""
    cameras, pads = camera_keys(keys), tactile_keys(keys)
    check_camera_dropout(camera_dropout, cameras)
    check_tactile_noise(tactile_noise, pads)
    return cameras, pads


def augment_training(obs: dict[str, Tensor], cameras: Sequence[str] = (), camera_dropout: float = 0.0,
                     pads: Sequence[str] = (), tactile_noise: float = 0.0,
                     rows: tuple[int, int, int] | None = None) -> dict[str, Tensor]:
    """A training batch's observations with both augmentations applied: camera dropout, then tactile noise.
    Every trainer (experts, routers, joint policies) augments through this one function, so the draws, and
    their order in torch's RNG stream, are the same whichever trains. ``rows``: see _drawn."""
    return add_tactile_noise(drop_cameras(obs, cameras, camera_dropout, rows)[0], pads, tactile_noise, rows)
