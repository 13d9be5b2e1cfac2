"""The silence gate (an extension, off unless a manifest sets "gate_silent").

An expert whose own inputs (all its keys but the robot state) are exactly zero over the whole observation
window, as a tactile pad is before contact, is left out of that chunk's composition, per sample, and the
remaining weights renormalize, just as for a missing sensor. With a threshold tau ("gate_threshold", raw
units: tactile pads read [0, 1], images 0..255), silent means no input's magnitude exceeds tau: a sensor with
a noise floor stays gated until a real contact (which drives pads to 1) opens it. With a closed width w
("gate_closed_width", metres), a tactile expert is never gated while the gripper is closed below w: silence in
a closed grip is evidence (the grasp is empty), not a blind sensor. With "gate_dead_camera", an expert that
reads images also sits out while any one of its cameras is silent (black: covered or dead), not only when all
are: a two-camera expert with one camera black is out of its training distribution, so an expert of the other
camera alone (a backup with a small weight) can take over. A silent modality carries no evidence, but its
expert still predicts a (state-only) action, and in the product that prediction pulls on the others. The gate
reads what the experts read, in raw units: noise added to a normalized input (the importance analysis) is
mapped back and can open it, as noise on the sensor itself does. When every expert of a sample is silent, none
is gated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from torch import Tensor

from consensus_cli.data.keys import ROBOT_STATE_KEY, ROBOT_STATE_LAYOUT, is_image_key
from consensus_cli.errors import ConsensusError
from consensus_cli.policy.modalities import MODALITIES


def _setting(value, key: str, gate_silent: bool, what: str, units: str, name: Callable[[str], str]) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ConsensusError(f"{name(key)} must be a finite number >= 0 ({units}), got {value!r}")
    if value > 0 and not gate_silent:
        raise ConsensusError(f"{name(key)} sets {what}: add {name('gate_silent')}, or drop it")
    return float(value)


@dataclass(frozen=True)
class SilenceGate:
    """The silence gate's settings (an extension, see the module docstring): ``threshold`` in raw input units
    (0: exactly zero), ``closed_width`` in metres of gripper opening (0: off). A policy or a training run
    without the gate holds None; build one from the options manifests, recipes and the CLI share with
    :meth:`from_options`, the one place they are checked."""

    threshold: float = 0.0
    closed_width: float = 0.0
    dead_camera: bool = False

    @classmethod
    def from_options(cls, gate_silent: bool, gate_threshold: float = 0.0, gate_closed_width: float = 0.0,
                     gate_dead_camera: bool = False, *, name: Callable[[str], str] = str) -> "SilenceGate | None":
        """The gate asked for, validated; None without ``gate_silent`` (then its options must stay unset). The
        options are the keys manifests and recipes use; an error names one as ``name(key)`` (the CLI passes
        its flags' spelling, a recipe its field's place)."""
        if not isinstance(gate_silent, bool):
            raise ConsensusError(f"{name('gate_silent')} is true or false, got {gate_silent!r}")
        t = _setting(gate_threshold, "gate_threshold", gate_silent, "the silence gate's threshold",
                     "raw input units; tactile pads read [0, 1]", name)
        w = _setting(gate_closed_width, "gate_closed_width", gate_silent, "when the gate keeps touch in",
                     "metres of gripper opening; 0: off", name)
        if not isinstance(gate_dead_camera, bool):
            raise ConsensusError(f"{name('gate_dead_camera')} is true or false, got {gate_dead_camera!r}")
        if gate_dead_camera and not gate_silent:
            raise ConsensusError(f"{name('gate_dead_camera')} sets when the gate drops a camera expert: add "
                                 f"{name('gate_silent')}, or drop it")
        return cls(t, w, gate_dead_camera) if gate_silent else None

    def options(self) -> dict:
        """What manifests and provenance record: the gate, and each setting only when set."""
        out: dict = {"gate_silent": True}
        if self.threshold > 0:
            out["gate_threshold"] = self.threshold
        if self.closed_width > 0:
            out["gate_closed_width"] = self.closed_width
        if self.dead_camera:
            out["gate_dead_camera"] = True
        return out

    def check_experts(self, experts: Sequence) -> None:
        """The dead-camera rule needs an expert that reads a camera; anything else is refused, not ignored."""
        if self.dead_camera and not any(is_image_key(k) for e in experts for k in e.obs_keys):
            raise ConsensusError("gate_dead_camera (--gate-dead-camera) leaves out camera experts, but none of the experts reads a "
                                 "camera: drop it")

    def silent(self, experts: Sequence, obs: dict, keep: Sequence[bool] | None = None) -> Tensor:
        return silent_experts(experts, obs, keep, self.threshold, self.closed_width, self.dead_camera)

    def describe(self) -> str:
        out = "silent experts gated out" + (f" (threshold {self.threshold:g})" if self.threshold else "")
        out += f", touch kept in below {self.closed_width:g} m of opening" if self.closed_width else ""
        return out + (", a camera expert out while any of its cameras is black" if self.dead_camera else "")


def gate_options(gate: SilenceGate | None) -> dict:
    """``gate.options()``, or nothing without a gate."""
    return gate.options() if gate is not None else {}


def silent_experts(experts: Sequence, obs: dict, keep: Sequence[bool] | None = None,
                   threshold: float = 0.0, closed_width: float = 0.0, dead_camera: bool = False) -> Tensor:
    """(B, N) bool: expert i reads only exact zeros (with ``threshold``: magnitudes <= threshold) in its own
    inputs (robot state aside) over sample b's observation window. ``obs`` holds raw observations (arrays or
    tensors); experts not kept are never silent. With ``closed_width``, an expert of a modality that senses
    the grasp (``Modality.senses_grasp``: tactile) is never silent while the gripper's width in the window's
    last robot state is below it: pads that read nothing in a closed grip say the grasp is empty. With
    ``dead_camera``, one silent image key (a black camera) is enough to make an expert silent."""
    B = len(next(iter(obs.values())))
    out = torch.zeros(B, len(experts), dtype=torch.bool)
    closed = None
    if closed_width > 0 and ROBOT_STATE_KEY in obs:
        lo = ROBOT_STATE_LAYOUT["gripper_width"][0]
        closed = torch.as_tensor(obs[ROBOT_STATE_KEY])[:, -1, lo].float().lt(closed_width).cpu()
    for i, e in enumerate(experts):
        own = [k for k in e.obs_keys if k != ROBOT_STATE_KEY]
        if own and (keep is None or keep[i]):
            raw = [torch.as_tensor(obs[k]).reshape(B, -1) for k in own]  # any dtype (uint8 images)
            quiet = torch.stack([x.eq(0).all(1) if threshold <= 0 else x.float().abs().le(threshold).all(1) for x in raw])
            out[:, i] = quiet.all(0).cpu()
            cams = [j for j, k in enumerate(own) if is_image_key(k)]
            if dead_camera and cams:
                out[:, i] |= quiet[cams].any(0).cpu()
            if closed is not None and getattr(MODALITIES.get(e.cfg.modality), "senses_grasp", False):
                out[:, i] &= ~closed
    return out


def gate_weights(weights: list[Tensor], silent: Tensor) -> tuple[list[Tensor], Tensor]:
    """Zero the weights of silent experts, per sample, and renormalize; samples whose remaining weight
    would be zero keep their weights. ``silent`` is (B, N) bool; returns the weights and the (B, N) gate."""
    mass = torch.stack([wi.sum(-1) for wi in weights], -1)  # (B, N)
    gate = silent & ((mass * (~silent)).sum(-1, keepdim=True) > 0)
    w = [wi * (~gate[:, i:i + 1]).to(wi.dtype) for i, wi in enumerate(weights)]
    total = sum(wi.sum(-1) for wi in w)
    return [wi / total.unsqueeze(-1) for wi in w], gate
