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

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from torch import Tensor

from consensus_cli.data.keys import key_kind
from consensus_cli.errors import ConsensusError

__all__ = ["Augmentation", "camera_keys", "tactile_keys", "drop_cameras", "add_tactile_noise"]


def camera_keys(keys: Sequence[str]) -> list[str]:
    """The RGB camera keys among observation keys, in their order."""
    return [k for k in keys if key_kind(k) == "rgb"]


def tactile_keys(keys: Sequence[str]) -> list[str]:
    """The tactile pad keys among observation keys, in their order."""
    return [k for k in keys if key_kind(k) == "tactile"]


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


@dataclass(frozen=True)
class Augmentation:
    """The training-window augmentations of one training (extensions, both off by default): camera dropout
    (the probability that a window loses one camera) and tactile noise (the highest noise level on a window's
    pads). The one place they are checked: the library's trainers, the CLI and recipes all build it, and an
    error names the option as ``name(key)`` (the CLI passes its flags' spelling, a recipe its field's place)."""

    camera_dropout: float = 0.0
    tactile_noise: float = 0.0

    def __post_init__(self):
        _check_levels(self.camera_dropout, self.tactile_noise, str)

    @classmethod
    def from_options(cls, camera_dropout: float = 0.0, tactile_noise: float = 0.0, *,
                     name: Callable[[str], str] = str) -> "Augmentation":
        _check_levels(camera_dropout, tactile_noise, name)
        return cls(float(camera_dropout), float(tactile_noise))

    def keys(self, keys: Sequence[str], name: Callable[[str], str] = str) -> tuple[list[str], list[str]]:
        """The (cameras, pads) among a trainer's observation keys, after one clear line if an augmentation that
        is on cannot apply to them (dropout with fewer than two cameras, noise with no pad)."""
        cameras, pads = camera_keys(keys), tactile_keys(keys)
        if self.camera_dropout > 0 and len(cameras) < 2:
            raise ConsensusError(f"{name('camera_dropout')} drops one camera of several, but the expert reads "
                                 f"{len(cameras)} ({', '.join(cameras) or 'none'}); leave it at 0 or train on a "
                                 "modality with two cameras")
        if self.tactile_noise > 0 and not pads:
            raise ConsensusError(f"{name('tactile_noise')} adds noise to tactile pads, but the expert reads none; "
                                 "leave it at 0 or train a tactile modality")
        return cameras, pads

    def apply(self, obs: dict[str, Tensor], cameras: Sequence[str], pads: Sequence[str],
              rows: tuple[int, int, int] | None = None) -> dict[str, Tensor]:
        """A training batch's observations with both augmentations applied: camera dropout, then tactile noise.
        Every trainer (experts, routers, joint policies) augments through this one method, so the draws, and
        their order in torch's RNG stream, are the same whichever trains. ``rows``: see _drawn."""
        return add_tactile_noise(drop_cameras(obs, cameras, self.camera_dropout, rows)[0], pads, self.tactile_noise,
                                 rows)

    def options(self) -> dict:
        """What provenance records: each augmentation only when it is on."""
        return {k: v for k, v in (("camera_dropout", self.camera_dropout), ("tactile_noise", self.tactile_noise)) if v}


def _check_levels(camera_dropout, tactile_noise, name: Callable[[str], str]) -> None:
    for key, value in (("camera_dropout", camera_dropout), ("tactile_noise", tactile_noise)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConsensusError(f"{name(key)} is a number, got {value!r}")
    if not 0.0 <= camera_dropout <= 1.0:
        raise ConsensusError(f"{name('camera_dropout')} is a probability in [0, 1], got {camera_dropout}")
    if not (tactile_noise >= 0 and math.isfinite(tactile_noise)):
        raise ConsensusError(f"{name('tactile_noise')} is a noise level >= 0 (pressures are in [0, 1]), got "
                             f"{tactile_noise}")
