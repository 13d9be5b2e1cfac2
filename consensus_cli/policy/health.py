"""Runtime sensor health check (an extension, off unless asked for: ``rollout --health-check``).

A :class:`HealthMonitor` belongs to one robot loop (one episode: it is reset with the episode). It sees every
observation the composed policy is given and keeps, per input stream, whether that stream is faulty now. At
every chunk the composed policy drops the experts with a faulty stream from the consensus (weight 0, the rest
renormalized by policy/composition.py), per sample, on the stacked and the reference path alike.

The rules, per stream (``step`` is the observation's index in the episode, 0 for the reset observation):

- ``nan``: any value of the newest observation is not finite (NaN or inf). Fires at once.
- ``black``: a camera whose newest image is exactly zero everywhere (no lit scene renders pure black; an
  occluded or dead camera does). A tactile pad is *not* black when it reads zeros: an untouched pad reads
  exactly zero, and so does a dead one. A dead pad is told apart by its partner: the pad read exact zeros on
  each of the last ``dead_pad_steps`` observations while the other pad of the gripper read contact on each
  of them and the gripper was closed below ``open_width_m``. A parallel gripper squeezing something loads
  both fingers (the squeeze goes through the object), so a live pad cannot read nothing while its partner
  reads a squeeze for that long; a pad brushing a wall with the gripper open, or both pads in free space,
  never fire. (On the scripted experts' episodes of all three tasks one pad read contact without the other
  for at most one step.) Two pads that die together read as an untouched gripper and are not detected.
- ``frozen``: the stream returned the bit-identical reading ``frozen_steps`` observations in a row (default
  10) while something should have changed it. A live sensor's reading changes when the scene does; the
  simulator's sensors have no noise, so a still scene reads identical frames (the scripted experts' episodes
  hold cameras still for up to 10 frames while the arm stands). So cameras, point clouds and features count
  as frozen only while the end effector moved at least ``min_motion_m`` over those observations. A tactile
  pad is frozen only on a non-zero reading (zeros are the resting reading) that stayed identical while the
  gripper's width changed by at least ``min_width_change_m``: in a steady grasp a saturated pad legitimately
  reads the same frame while the arm carries the object (seen on the spoon task for 16 steps).

The robot state joins every expert, so a non-finite robot state makes every expert faulty (``nan``). A
frozen or constant robot state is not a fault: a robot standing still reads a constant state.

Fail-safe: when every expert of a sample is faulty (every one with a weight: a manual weight of 0 never
composes), no chunk is sampled; the policy holds position (the
robot pose when it began, the last gripper command) one step at a time, recording a ``fail-safe`` event,
until a stream recovers. Faults clear when their rule stops holding (a ``cleared`` event); the expert then
rejoins the consensus at its next chunk.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Callable, Sequence

import numpy as np

from consensus_cli.data.keys import ROBOT_STATE_KEY, ROBOT_STATE_LAYOUT, key_kind
from consensus_cli.errors import ConsensusError

FAULT_KINDS = ("nan", "black", "frozen")  # in order of precedence when a stream shows several
FAIL_SAFE = "fail-safe"
_EE = ROBOT_STATE_LAYOUT["ee_pos"]
_WIDTH = ROBOT_STATE_LAYOUT["gripper_width"][0]
PAD_PARTNER = {"tactile_left": "tactile_right", "tactile_right": "tactile_left"}


def _check_steps(value, what: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 2:
        raise ConsensusError(f"{what} must be a whole number >= 2 (observation steps), got {value!r}")


@dataclass(frozen=True)
class HealthCheck:
    """The health check's settings (see the module docstring); ``monitor`` gives one episode's monitor."""

    frozen_steps: int = 10
    dead_pad_steps: int = 10
    min_motion_m: float = 0.005
    min_width_change_m: float = 0.002
    open_width_m: float = 0.085

    def __post_init__(self):
        for name in ("frozen_steps", "dead_pad_steps"):
            _check_steps(getattr(self, name), f"health check {name}")
        for name in ("min_motion_m", "min_width_change_m", "open_width_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConsensusError(f"health check {name} must be a finite number >= 0 (metres), got {v!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    def monitor(self, experts: Sequence[tuple[str, Sequence[str]]],
                weighted: Sequence[bool] | None = None) -> "HealthMonitor":
        """A fresh monitor for experts given as (name, obs keys) pairs; ``weighted``: which of them carry weight
        (manual weight 0 never composes, so it does not count against the fail-safe; default all)."""
        return HealthMonitor(self, experts, weighted=None if weighted is None else [bool(x) for x in weighted])


@dataclass
class _Stream:
    last: np.ndarray | None = None
    same: int = 0  # consecutive observations equal to the one before
    dead: int = 0  # consecutive observations of a dead-looking pad
    kind: str | None = None


@dataclass
class HealthMonitor:
    """One episode's sensor health: ``observe`` each observation, ``faults()`` per expert, ``events``."""

    check: HealthCheck
    experts: Sequence[tuple[str, Sequence[str]]]
    weighted: list[bool] | None = None
    step: int = -1
    events: list[dict] = field(default_factory=list)
    streams: dict[str, _Stream] = field(default_factory=dict)
    states: deque = field(default_factory=deque)  # the robot states of the last frozen_steps observations
    pose: np.ndarray | None = None  # the newest finite robot state
    _expert_faults: list = field(default_factory=list)
    _fail_safe: bool = False
    _hold: np.ndarray | None = None

    def __post_init__(self):
        self.experts = [(str(n), list(k)) for n, k in self.experts]
        self.states = deque(maxlen=self.check.frozen_steps)
        self._expert_faults = [None] * len(self.experts)

    def observe(self, obs: dict) -> None:
        """Take the next observation ({key: array}) and update every stream's and expert's fault."""
        self.step += 1
        obs = {k: np.asarray(v) for k, v in obs.items()}
        rs = obs.get(ROBOT_STATE_KEY)
        if rs is not None:
            finite = bool(np.all(np.isfinite(rs)))
            self.states.append(rs.astype(np.float64) if finite else None)
            if finite:
                self.pose = rs.astype(np.float32)
        for key, x in obs.items():
            st = self.streams.setdefault(key, _Stream())
            st.same = st.same + 1 if st.last is not None and np.array_equal(x, st.last) else 0
            st.last = x.copy()
        for key, x in obs.items():
            self.streams[key].kind = self._kind(key, x, obs)
        self._update_experts()

    # --- the rules ------------------------------------------------------------------------------
    def _kind(self, key: str, x: np.ndarray, obs: dict) -> str | None:
        st = self.streams[key]
        if x.dtype.kind in "fc" and not np.all(np.isfinite(x)):
            st.dead = 0
            return "nan"
        if key == ROBOT_STATE_KEY:
            return None
        kind = key_kind(key)
        if kind == "rgb" and not x.any():
            return "black"
        if kind == "tactile":
            partner = obs.get(PAD_PARTNER.get(key, ""))
            closed = self.pose is not None and float(self.pose[_WIDTH]) < self.check.open_width_m
            dead_now = (partner is not None and not x.any() and closed and bool(np.all(np.isfinite(partner)))
                        and bool(partner.any()))
            st.dead = st.dead + 1 if dead_now else 0
            if st.dead >= self.check.dead_pad_steps:
                return "black"
            if x.any() and st.same >= self.check.frozen_steps - 1 and self._width_change() >= self.check.min_width_change_m:
                return "frozen"
            return None
        if st.same >= self.check.frozen_steps - 1 and self._motion() >= self.check.min_motion_m:
            return "frozen"
        return None

    def _window(self) -> list[np.ndarray] | None:
        if len(self.states) < self.check.frozen_steps or any(s is None for s in self.states):
            return None
        return list(self.states)

    def _motion(self) -> float:
        """How far the end effector got from where it was frozen_steps observations ago (metres)."""
        w = self._window()
        if w is None:
            return 0.0
        ee = np.stack([s[_EE[0]:_EE[1]] for s in w])
        return float(np.linalg.norm(ee - ee[0], axis=1).max())

    def _width_change(self) -> float:
        w = self._window()
        if w is None:
            return 0.0
        widths = [float(s[_WIDTH]) for s in w]
        return max(widths) - min(widths)

    def _update_experts(self) -> None:
        robot = self.streams.get(ROBOT_STATE_KEY)
        for i, (name, keys) in enumerate(self.experts):
            found = None
            if robot is not None and robot.kind is not None:
                found = (robot.kind, ROBOT_STATE_KEY)
            else:
                bad = [(FAULT_KINDS.index(self.streams[k].kind), k) for k in keys
                       if k in self.streams and self.streams[k].kind is not None]
                if bad:
                    found = (FAULT_KINDS[min(bad)[0]], min(bad)[1])
            before = self._expert_faults[i]
            if found != before:
                if before is not None:
                    self.events.append({"step": self.step, "expert": name, "kind": before[0], "key": before[1],
                                        "cleared": True})
                if found is not None:
                    self.events.append({"step": self.step, "expert": name, "kind": found[0], "key": found[1]})
            self._expert_faults[i] = found
        weighted = self.weighted or [True] * len(self.experts)
        all_bad = any(weighted) and all(f is not None for f, w in zip(self._expert_faults, weighted) if w)
        if all_bad and not self._fail_safe:
            self._hold = None if self.pose is None else self.pose.copy()  # where the fail-safe holds
        if all_bad != self._fail_safe:
            self.events.append({"step": self.step, "expert": "all", "kind": FAIL_SAFE,
                                **({} if all_bad else {"cleared": True})})
        self._fail_safe = all_bad

    # --- what the policy reads ------------------------------------------------------------------
    def faults(self) -> list[str | None]:
        """Per expert: the kind of its fault now, or None."""
        return [None if f is None else f[0] for f in self._expert_faults]

    def faulty(self) -> np.ndarray:
        """(N,) bool: the experts faulty now."""
        return np.array([f is not None for f in self._expert_faults], dtype=bool)

    @property
    def fail_safe(self) -> bool:
        return self._fail_safe

    def hold_action(self, last_action: np.ndarray | None) -> np.ndarray:
        """The fail-safe action: stay at the robot pose of the fail-safe's onset (the newest finite one then),
        keep the last gripper command."""
        grip = float(last_action[9]) if last_action is not None else 0.0
        pose = self._hold if self._hold is not None else self.pose
        if pose is not None:
            return np.concatenate([pose[_EE[0]:_EE[1]], pose[3:9], [grip]]).astype(np.float32)
        if last_action is not None:
            return np.asarray(last_action, dtype=np.float32).copy()
        raise ConsensusError(f"every expert is faulty at step {self.step} ({self.describe()}) and the robot state "
                             "was never finite: there is no pose to hold; check the robot state stream")

    def describe(self) -> str:
        return ", ".join(f"{n} {f[0]} ({f[1]})" for (n, _), f in zip(self.experts, self._expert_faults) if f) or "none"


def summarize_faults(per_episode: Sequence[list[dict] | None]) -> dict | None:
    """The rollout summary's fault record from the episodes' events (None when no episode ran the check)."""
    runs = [e for e in per_episode if e is not None]
    if not runs:
        return None
    onsets = [ev for evs in runs for ev in evs if not ev.get("cleared")]
    counts: dict[str, int] = {}
    for ev in onsets:
        label = f"{ev['expert']} {ev['kind']}"
        counts[label] = counts.get(label, 0) + 1
    return {"episodes_checked": len(runs), "episodes_with_faults": sum(1 for evs in runs if evs),
            "fail_safe_episodes": sum(1 for evs in runs if any(ev["kind"] == FAIL_SAFE for ev in evs)),
            "faults": dict(sorted(counts.items()))}


def health_from_options(health_check: bool, frozen_steps: int | None = None,
                        name: Callable[[str], str] = str) -> HealthCheck | None:
    """The command line's ``--health-check [--health-frozen-steps N]``, checked; None without the check. An
    error names the options as ``name`` does ``health_check`` and ``frozen_steps`` (the CLI: its flags)."""
    if frozen_steps is not None and not health_check:
        raise ConsensusError(f"{name('frozen_steps')} sets the health check's frozen rule: add "
                             f"{name('health_check')}, or drop it")
    if not health_check:
        return None
    if frozen_steps is not None:
        _check_steps(frozen_steps, name("frozen_steps"))
    return HealthCheck() if frozen_steps is None else HealthCheck(frozen_steps=frozen_steps)
