"""One episode's record: what a rollout keeps of an episode (success, completion time, sub-tasks, events, the
policy's per-step info) and the video frame it shows, shared by the serial, pool and lockstep runners."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from consensus_cli.errors import ConsensusError

SUBTASK_KEYS = ("reached", "touched", "grasped", "lifted")  # the occluded marker's; tasks name their own


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    completion_time_s: float  # time of success; the time limit for failures
    steps: int
    subtasks: dict[str, bool]
    events: list[dict] = field(default_factory=list)
    policy_info: dict[str, list] = field(default_factory=dict)  # per-step numeric last_info entries
    error: str | None = None
    faults: list[dict] | None = None  # with the health check: sensor fault events (step, expert, kind, key)

    def to_dict(self) -> dict:
        return {
            "seed": self.seed, "success": self.success, "completion_time_s": self.completion_time_s,
            "steps": self.steps, "subtasks": self.subtasks, "events": self.events,
            "policy_info": self.policy_info, **({"error": self.error} if self.error else {}),
            **({"faults": self.faults} if self.faults is not None else {}),
        }


def fault_events(state) -> list[dict] | None:
    """The sensor fault events of a robot loop's state (``state.health``, policy/health.py), None without
    the health check."""
    health = getattr(state, "health", None)
    return None if health is None else [dict(e) for e in health.events]


def chunk_units(policy, max_steps: int) -> int:
    """Progress units of one episode: the most chunks it can sample (ceil(max_steps / n_action_steps)) for a
    policy that reports its chunks (``last_info["new_chunk"]``), else 1 (one per episode)."""
    n = getattr(policy, "n_action_steps", None)
    return max(1, -(-int(max_steps) // int(n))) if isinstance(n, int) and n > 0 else 1


def new_chunk(last_info) -> bool:
    return isinstance(last_info, dict) and bool(last_info.get("new_chunk"))


def _numeric(v) -> Any:
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, float, np.integer, np.floating)):
        return float(v)
    if isinstance(v, np.ndarray) and v.dtype.kind in "fiub":
        return v.astype(float).tolist()
    if hasattr(v, "detach"):  # torch tensor
        return v.detach().cpu().numpy().astype(float).tolist()
    if isinstance(v, (list, tuple)) and all(isinstance(x, (int, float, np.integer, np.floating)) for x in v):
        return [float(x) for x in v]
    if isinstance(v, dict):
        out = {k: _numeric(x) for k, x in v.items()}
        return {k: x for k, x in out.items() if x is not None} or None
    return None


def record_policy_info(policy_info: dict[str, list], last_info) -> None:
    """Append the numeric entries of a policy's ``last_info`` to the per-step record."""
    if isinstance(last_info, dict):
        for k, v in last_info.items():
            nv = _numeric(v)
            if nv is not None:
                policy_info.setdefault(k, []).append(nv)


def check_policy_keys(keys, obs_keys) -> None:
    """Refuse an env that lacks observation keys the policy reads."""
    missing = [k for k in (keys or ()) if k not in obs_keys]
    if missing:
        raise ConsensusError(
            f"the policy needs observation keys {missing} that this env does not provide (it has {sorted(obs_keys)}): "
            "evaluate it on the task it was trained on"
        )


def episode_result(env, seed: int, steps: int, info: dict, error: str | None,
                   policy_info: dict[str, list] | None = None) -> EpisodeResult:
    """The EpisodeResult of an episode that ended after `steps` steps with `info` (its last step's)."""
    base = env.unwrapped
    success = bool(info.get("success", False)) and error is None
    limit = base.max_steps * base.sim.control_dt_s
    return EpisodeResult(
        seed=int(seed), success=success,
        completion_time_s=float(info["sim_time_s"]) if success else float(limit), steps=steps,
        subtasks={k: bool(info.get(k, False)) for k in getattr(base.task, "subtask_keys", SUBTASK_KEYS)},
        events=list(info.get("perturbation_events", [])), policy_info=dict(policy_info or {}), error=error,
    )


def compose_video_frame(env, obs: dict) -> np.ndarray:
    """Third-person view with both side cameras (as the policy sees them) stacked on the right."""
    import cv2

    third = env.unwrapped.render()
    h = third.shape[0]
    cams = [obs[k] for k in env.unwrapped.camera_names if k in obs]
    side = [cv2.resize(c, (h * c.shape[1] // c.shape[0] // 2, h // 2), interpolation=cv2.INTER_NEAREST) for c in cams]
    col = np.concatenate(side, axis=0) if side else np.zeros((h, 1, 3), np.uint8)
    col = col[:h] if col.shape[0] >= h else np.pad(col, ((0, h - col.shape[0]), (0, 0), (0, 0)))
    return np.concatenate([third, col], axis=1)

