"""Generic rollout runner: any policy with ``reset()`` / ``act(obs) -> (10,)`` on a simulated task.

- Policies: anything with ``reset()`` and ``act(obs)``; optional ``attach_env(env)`` (privileged
  policies such as the scripted expert get the env before each episode), ``obs_keys`` (only those
  observation keys are passed; all when absent), ``last_info`` (a dict read after every act();
  numeric entries, e.g. consensus weights, are recorded per step in the episode result).
- Seeds: episode i runs seed ``seed + i``. Evaluation seeds must not overlap the seeds the training
  data came from: :func:`check_seed_overlap` refuses when they are known.
- Parallel: ``workers > 1`` runs episodes in spawned processes (each builds its own env and its own
  copy of the policy, from ``policy_factory`` when given); results are ordered by seed and equal to
  a serial run. ``reposition`` couples consecutive episodes, so it always runs serially.
- Metrics: success rate with a 95% Wilson interval, mean completion time with failures counted as
  the time limit, and sub-task rates.
"""

from __future__ import annotations

import math
import multiprocessing as mp
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from consensus_cli.errors import ConsensusError

SUBTASK_KEYS = ("reached", "touched", "grasped", "lifted")  # the occluded marker's; tasks name their own


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion."""
    if n <= 0:
        return (0.0, 1.0)
    phat = successes / n
    denom = 1 + z * z / n
    centre = (phat + z * z / (2 * n)) / denom
    half = z * math.sqrt(phat * (1 - phat) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes <= 0 else max(0.0, centre - half)  # exact at the ends (else a rounding error past them)
    hi = 1.0 if successes >= n else min(1.0, centre + half)
    return (lo, hi)


def _as_seed_set(train_seeds) -> set[int] | None:
    if train_seeds is None:
        return None
    if isinstance(train_seeds, range):
        return set(train_seeds)
    if isinstance(train_seeds, dict) and {"start", "stop"} <= set(train_seeds):
        return set(range(int(train_seeds["start"]), int(train_seeds["stop"])))
    if isinstance(train_seeds, (list, tuple, set, np.ndarray)):
        vals = list(train_seeds)
        if len(vals) == 2 and isinstance(train_seeds, tuple) and all(isinstance(v, (int, np.integer)) for v in vals):
            return set(range(int(vals[0]), int(vals[1])))  # (start, stop)
        return {int(v) for v in vals}
    return None


def check_seed_overlap(eval_seeds: Iterable[int], train_seeds) -> None:
    """Raise ConsensusError when evaluation seeds overlap the data's collection seeds (if known)."""
    known = _as_seed_set(train_seeds)
    if not known:
        return
    both = sorted(set(int(s) for s in eval_seeds) & known)
    if both:
        lo, hi = min(known), max(known)
        raise ConsensusError(
            f"evaluation seeds overlap the training data's collection seeds ({len(both)} shared, e.g. {both[:5]}; "
            f"data seeds span {lo}..{hi}): pick --seed above {hi} (or below {lo} - the number of episodes)"
        )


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

    def to_dict(self) -> dict:
        return {
            "seed": self.seed, "success": self.success, "completion_time_s": self.completion_time_s,
            "steps": self.steps, "subtasks": self.subtasks, "events": self.events,
            "policy_info": self.policy_info, **({"error": self.error} if self.error else {}),
        }


@dataclass
class RolloutSummary:
    task: str
    episodes: list[EpisodeResult]
    time_limit_s: float
    perturbations: list[str]
    seeds: list[int]

    @property
    def n(self) -> int:
        return len(self.episodes)

    @property
    def successes(self) -> int:
        return sum(e.success for e in self.episodes)

    @property
    def subtask_keys(self) -> list[str]:
        """The sub-task flags the episodes report, in the task's order."""
        keys: list[str] = []
        for e in self.episodes:
            keys += [k for k in e.subtasks if k not in keys]
        return keys

    def to_dict(self) -> dict:
        n = self.n
        lo, hi = wilson_interval(self.successes, n)
        return {
            "task": self.task,
            "episodes": n,
            "seeds": [self.seeds[0], self.seeds[-1] + 1] if self.seeds else [],
            "perturbations": self.perturbations,
            "time_limit_s": self.time_limit_s,
            "success_rate": self.successes / n if n else 0.0,
            "success_ci95": [lo, hi],
            "mean_completion_time_s": float(np.mean([e.completion_time_s for e in self.episodes])) if n else None,
            "subtask_rates": {k: float(np.mean([e.subtasks.get(k, False) for e in self.episodes]))
                              for k in self.subtask_keys},
            "per_episode": [e.to_dict() for e in self.episodes],
        }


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


def run_episode(env, policy, seed: int, *, record_frames: bool = False, options: dict | None = None):
    """One episode; returns (EpisodeResult, frames or None)."""
    if hasattr(policy, "attach_env"):
        policy.attach_env(env)
    obs, info = env.reset(seed=seed, options=options)
    policy.reset()
    keys = getattr(policy, "obs_keys", None)
    missing = [k for k in (keys or ()) if k not in obs]
    if missing:
        raise ConsensusError(
            f"the policy needs observation keys {missing} that this env does not provide (it has {sorted(obs)}): "
            "evaluate it on the task it was trained on"
        )
    frames = [compose_video_frame(env, obs)] if record_frames else None
    policy_info: dict[str, list] = {}
    base = env.unwrapped
    steps, error = 0, None
    while True:
        pobs = {k: obs[k] for k in keys if k in obs} if keys else obs
        action = np.asarray(policy.act(pobs), dtype=np.float32).reshape(-1)
        li = getattr(policy, "last_info", None)
        if isinstance(li, dict):
            for k, v in li.items():
                nv = _numeric(v)
                if nv is not None:
                    policy_info.setdefault(k, []).append(nv)
        try:
            obs, _, term, trunc, info = env.step(action)
        except ConsensusError as e:  # a bad action ends the episode as a failure
            error, term, trunc = str(e), False, True
        steps += 1
        if record_frames and error is None:
            frames.append(compose_video_frame(env, obs))
        if term or trunc:
            break
    success = bool(info.get("success", False)) and error is None
    limit = base.max_steps * base.sim.control_dt_s
    result = EpisodeResult(
        seed=int(seed), success=success,
        completion_time_s=float(info["sim_time_s"]) if success else float(limit), steps=steps,
        subtasks={k: bool(info.get(k, False)) for k in getattr(base.task, "subtask_keys", SUBTASK_KEYS)},
        events=list(info.get("perturbation_events", [])), policy_info=policy_info, error=error,
    )
    return result, frames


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


# --- worker processes ---------------------------------------------------------------------------
_W: dict = {}


def _worker_init(task: str, env_kwargs: dict, perturbations: list[str], policy, policy_factory) -> None:
    import torch

    from consensus_cli.sim import make_env

    torch.set_num_threads(1)  # one episode per process at batch 1: threads would only oversubscribe the cores
    from consensus_cli.sim.perturbations import apply_perturbations

    _W["env"] = apply_perturbations(make_env(task, **env_kwargs), perturbations)
    _W["policy"] = policy_factory() if policy_factory is not None else policy


def _worker_run(args) -> tuple[dict, list | None]:
    seed, record = args
    res, frames = run_episode(_W["env"], _W["policy"], seed, record_frames=record)
    return res, frames


def run_rollouts(
    policy=None,
    *,
    task: str,
    episodes: int,
    seed: int,
    perturbations: Sequence[str] = (),
    workers: int = 1,
    env_kwargs: dict | None = None,
    policy_factory: Callable[[], Any] | None = None,
    train_seeds=None,
    video_episodes: int = 0,
    progress: Callable[[EpisodeResult], None] | None = None,
) -> tuple[RolloutSummary, list[list[np.ndarray]]]:
    """Run `episodes` episodes on seeds seed..seed+episodes-1; returns (summary, video frames per episode).

    `video_episodes` first episodes keep their frames. `train_seeds` (range / list / (start, stop))
    are refused as evaluation seeds.
    """
    from consensus_cli.sim import canonical_task, make_env
    from consensus_cli.sim.perturbations import apply_perturbations, parse_perturbations

    if policy is None and policy_factory is None:
        raise ConsensusError("run_rollouts needs a policy (or a policy_factory)")
    if episodes < 1:
        raise ConsensusError(f"--episodes must be >= 1, got {episodes}")
    if workers < 1:
        raise ConsensusError(f"--workers must be >= 1, got {workers}")
    task = canonical_task(task)
    perts = parse_perturbations(list(perturbations))
    spec_strs = [str(pz) for pz in perts]
    env_kwargs = dict(env_kwargs or {})
    seeds = list(range(seed, seed + episodes))
    check_seed_overlap(seeds, train_seeds)
    if any(pz.kind == "reposition" for pz in perts):
        workers = 1  # consecutive executions are coupled
    jobs = [(s, i < video_episodes) for i, s in enumerate(seeds)]
    results: list[EpisodeResult] = []
    videos: list[list[np.ndarray]] = []
    probe = make_env(task, **env_kwargs)
    time_limit = probe.max_steps * probe.sim.control_dt_s
    if workers == 1:
        env = apply_perturbations(probe, spec_strs)
        pol = policy_factory() if policy_factory is not None else policy
        for s, rec in jobs:
            res, frames = run_episode(env, pol, s, record_frames=rec)
            results.append(res)
            if frames:
                videos.append(frames)
            if progress:
                progress(res)
        env.close()
    else:
        probe.close()
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(workers, len(jobs)), initializer=_worker_init,
                      initargs=(task, env_kwargs, spec_strs, policy if policy_factory is None else None, policy_factory)) as pool:
            for res, frames in pool.imap(_worker_run, jobs, chunksize=1):
                results.append(res)
                if frames:
                    videos.append(frames)
                if progress:
                    progress(res)
    results.sort(key=lambda r: r.seed)
    return RolloutSummary(task, results, time_limit, spec_strs, seeds), videos


def write_video(path, episodes_frames: list[list[np.ndarray]], fps: int = 10) -> None:
    """Write frames (RGB) as an mp4 (cv2 mp4v), atomically."""
    import cv2

    from consensus_cli.fileio import atomic_path

    frames = [f for ep in episodes_frames for f in ep]
    if not frames:
        raise ConsensusError("no frames to write to the video")
    h, w = frames[0].shape[:2]
    with atomic_path(path) as tmp:
        tmp_mp4 = tmp.with_suffix(".mp4")
        writer = cv2.VideoWriter(str(tmp_mp4), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if not writer.isOpened():
            raise ConsensusError(f"cannot open a video writer for {path}: check the folder and the .mp4 name")
        for f in frames:
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        writer.release()
        tmp_mp4.replace(tmp)
