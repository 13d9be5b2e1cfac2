"""Generic rollout runner: any policy with ``reset()`` / ``act(obs) -> (10,)`` on a simulated task.

- Policies: anything with ``reset()`` and ``act(obs)``; optional ``attach_env(env)`` (privileged
  policies such as the scripted expert get the env before each episode), ``obs_keys`` (only those
  observation keys are passed; all when absent), ``last_info`` (a dict read after every act();
  numeric entries, e.g. consensus weights, are recorded per step in the episode result).
- Seeds: episode i runs seed ``seed + i``. Evaluation seeds must not overlap the seeds the training
  data came from: :func:`check_seed_overlap` refuses when they are known.
- Serial (``workers=1``, the reference): :func:`run_episode`, one episode after another.
- Lockstep (``workers > 1``, policies with ``act_many`` / ``new_episode`` such as the composed policy):
  ``workers`` env processes step their simulators together while this process holds the one policy and
  samples the chunks of all of them in batched calls (:mod:`consensus_cli.evaluation.lockstep`).
  Per-seed results are bitwise equal to the serial run's: every chunk, serial or lockstep, is sampled
  in a batch of exactly ``lockstep.POLICY_BATCH`` rows (padded) with ``lockstep.POLICY_THREADS``
  torch threads, so its arithmetic does not depend on which episodes share the call.
- Pool (``workers > 1``, other policies, e.g. the scripted expert that needs the env itself): episodes
  in spawned processes, each with its own env and its own copy of the policy (from ``policy_factory``
  when given); results are ordered by seed and equal to a serial run.
- ``reposition`` couples consecutive episodes, so it always runs serially.
- Metrics: success rate with a 95% Wilson interval, mean completion time with failures counted as
  the time limit, and sub-task rates.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from consensus_cli.errors import ConsensusError
from consensus_cli.evaluation.episode import (EpisodeResult, check_policy_keys,  # noqa: F401 (re-exported)
                                              chunk_units, compose_video_frame, episode_result, fault_events,
                                              new_chunk, record_policy_info)
from consensus_cli.policy.health import summarize_faults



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


def check_seed_overlap(eval_seeds: Iterable[int], train_seeds, name: Callable[[str], str] = str) -> None:
    """Raise ConsensusError when evaluation seeds overlap the data's collection seeds (if known); the message
    names the first seed as ``name("seed")`` does (the CLI: its flag)."""
    known = _as_seed_set(train_seeds)
    if not known:
        return
    both = sorted(set(int(s) for s in eval_seeds) & known)
    if both:
        lo, hi = min(known), max(known)
        raise ConsensusError(
            f"evaluation seeds overlap the training data's collection seeds ({len(both)} shared, e.g. {both[:5]}; "
            f"data seeds span {lo}..{hi}): pick {name('seed')} above {hi} (or below {lo} - the number of episodes)"
        )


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
            **self._faults(),
        }

    def _faults(self) -> dict:
        """With the health check: its record over the episodes (derived from them, so a merge rebuilds it)."""
        summary = summarize_faults([e.faults for e in self.episodes])
        return {} if summary is None else {"sensor_faults": summary}


def run_episode(env, policy, seed: int, *, record_frames: bool = False, options: dict | None = None,
                batch: int | None = None, chunk_progress: Callable[..., None] | None = None):
    """One episode; returns (EpisodeResult, frames or None).

    A policy with ``act_many`` (the composed policy) samples its chunks in a batch of ``batch`` rows
    (default ``lockstep.POLICY_BATCH``; the other rows are throwaway copies), as lockstep runs do, so
    the two give bitwise equal episodes; ``batch=1`` is the plain ``policy.act``. ``chunk_progress(advance=k)``
    is called once per chunk sampled and, at the end, with the chunks the episode left unused
    (``episode.chunk_units`` per episode in all)."""
    from consensus_cli.evaluation.lockstep import POLICY_BATCH, act_padded, supports_lockstep

    if hasattr(policy, "attach_env"):
        policy.attach_env(env)
    obs, info = env.reset(seed=seed, options=options)
    policy.reset()
    keys = getattr(policy, "obs_keys", None)
    check_policy_keys(keys, obs)
    batch = POLICY_BATCH if batch is None else int(batch)
    padded = batch > 1 and supports_lockstep(policy)
    frames = [compose_video_frame(env, obs)] if record_frames else None
    policy_info: dict[str, list] = {}
    steps, error, chunks = 0, None, 0
    units = chunk_units(policy, env.unwrapped.max_steps)
    while True:
        pobs = {k: obs[k] for k in keys if k in obs} if keys else obs
        if padded:
            action = act_padded(policy, [policy.state], [pobs], batch)[0]
        else:
            action = np.asarray(policy.act(pobs), dtype=np.float32).reshape(-1)
        record_policy_info(policy_info, getattr(policy, "last_info", None))
        if chunk_progress is not None and new_chunk(getattr(policy, "last_info", None)) and chunks < units:
            chunks += 1
            chunk_progress(advance=1)
        try:
            obs, _, term, trunc, info = env.step(action)
        except ConsensusError as e:  # a bad action ends the episode as a failure
            error, term, trunc = str(e), False, True
        steps += 1
        if record_frames and error is None:
            frames.append(compose_video_frame(env, obs))
        if term or trunc:
            break
    if chunk_progress is not None:
        chunk_progress(advance=units - chunks)
    result = episode_result(env, seed, steps, info, error, policy_info)
    result.faults = fault_events(getattr(policy, "state", None))
    return result, frames


# --- pool worker processes (policies without act_many; the pre-lockstep path) --------------------------
_W: dict = {}


def _worker_init(task: str, env_kwargs: dict, perturbations: list[str], policy, policy_factory, batch: int) -> None:
    import torch

    from consensus_cli.sim import make_env

    torch.set_num_threads(1)  # one episode per process: threads would only oversubscribe the cores
    from consensus_cli.sim.perturbations import apply_perturbations

    _W["env"] = apply_perturbations(make_env(task, **env_kwargs), perturbations)
    _W["policy"] = policy_factory() if policy_factory is not None else policy
    _W["batch"] = batch


def _worker_run(args) -> tuple[dict, list | None]:
    seed, record = args
    res, frames = run_episode(_W["env"], _W["policy"], seed, record_frames=record, batch=_W["batch"])
    return res, frames


def pool_rollouts(policy, policy_factory, *, task: str, jobs: list[tuple[int, bool]], perturbations: list[str],
                  workers: int, env_kwargs: dict, progress=None, batch: int | None = None):
    """Episodes in `workers` spawned processes, each running whole episodes with its own env and policy copy
    (``batch=1``: chunks at batch 1, as before lockstep evaluation). Returns (results in job order, frames)."""
    from consensus_cli.evaluation.lockstep import POLICY_BATCH
    from consensus_cli.procs import cap_workers, worker_initializer

    results, videos = [], []
    ctx = mp.get_context("spawn")
    with ctx.Pool(cap_workers(workers, len(jobs)), initializer=worker_initializer(_worker_init),
                  initargs=(task, env_kwargs, perturbations, policy if policy_factory is None else None, policy_factory,
                            POLICY_BATCH if batch is None else batch)) as pool:
        for res, frames in pool.imap(_worker_run, jobs, chunksize=1):
            results.append(res)
            if frames:
                videos.append(frames)
            if progress:
                progress(res)
    return results, videos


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
    engine: str = "auto",
    chunk_progress: Callable[..., None] | None = None,
) -> tuple[RolloutSummary, list[list[np.ndarray]]]:
    """Run `episodes` episodes on seeds seed..seed+episodes-1; returns (summary, video frames per episode).

    ``workers=1`` runs them one after another (the reference); ``workers > 1`` runs `workers` envs in
    lockstep with batched policy calls when the policy has ``act_many`` (same per-seed results as
    serial), else whole episodes in a pool of processes (``engine="pool"`` forces the pool).
    `video_episodes` first episodes keep their frames. `train_seeds` (range / list / (start, stop))
    are refused as evaluation seeds. ``chunk_progress(advance=0, total=None)``: per-chunk progress, first
    called with ``total`` (episodes x the most chunks an episode can sample), then with ``advance`` once per
    chunk sampled (serial and lockstep alike) and with the unused rest when an episode ends; a pool of
    whole episodes advances by an episode's share when it ends.
    """
    from consensus_cli.evaluation.lockstep import lockstep_rollouts, policy_threads, supports_lockstep
    from consensus_cli.sim import canonical_task, make_env
    from consensus_cli.sim.perturbations import apply_perturbations, parse_perturbations

    if policy is None and policy_factory is None:
        raise ConsensusError("run_rollouts needs a policy (or a policy_factory)")
    if episodes < 1:
        raise ConsensusError(f"episodes must be >= 1, got {episodes}")
    if workers < 1:
        raise ConsensusError(f"workers must be >= 1, got {workers}")
    if engine not in ("auto", "pool"):
        raise ConsensusError(f"engine must be 'auto' or 'pool', got {engine!r}")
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
    pol = None
    if workers == 1 or engine == "auto":
        pol = policy_factory() if policy_factory is not None else policy
    units = chunk_units(pol if pol is not None else policy, probe.max_steps)
    if chunk_progress is not None:
        chunk_progress(total=units * len(seeds))
    if workers == 1:
        env = apply_perturbations(probe, spec_strs)
        try:
            with policy_threads(pol):
                for s, rec in jobs:
                    res, frames = run_episode(env, pol, s, record_frames=rec, chunk_progress=chunk_progress)
                    results.append(res)
                    if frames:
                        videos.append(frames)
                    if progress:
                        progress(res)
        finally:
            env.close()
    elif engine == "auto" and supports_lockstep(pol):
        probe.close()
        results, by_seed = lockstep_rollouts(pol, task=task, seeds=seeds, perturbations=spec_strs, workers=workers,
                                             env_kwargs=env_kwargs, record={s for s, rec in jobs if rec},
                                             progress=progress, chunk_progress=chunk_progress, units=units)
        videos = [by_seed[s] for s, rec in jobs if rec and by_seed.get(s)]
    else:
        probe.close()
        def whole(res) -> None:  # a pool's episodes report at their end: an episode's share of the units
            if chunk_progress is not None:
                chunk_progress(advance=units)
            if progress:
                progress(res)

        results, videos = pool_rollouts(policy, policy_factory, task=task, jobs=jobs, perturbations=spec_strs,
                                        workers=workers, env_kwargs=env_kwargs, progress=whole)
    results.sort(key=lambda r: r.seed)
    return RolloutSummary(task, results, time_limit, spec_strs, seeds), videos


def rollout(policy, task: str | None = None, *, episodes: int = 1, seed: int = 1000,
            perturbations: Sequence[str] = (), workers: int = 1, time_limit_s: float | None = None,
            device: str = "cpu", health_check: bool = False) -> RolloutSummary:
    """Evaluate ``policy`` in simulation, as ``consensus rollout`` does: a manifest or expert file path, or a loaded
    policy. ``task`` defaults to the one the policy was trained on; seeds ``seed..seed+episodes-1`` (refused where
    they overlap the training data's); ``time_limit_s`` shortens or lengthens the task's episodes. Returns the
    summary (``.to_dict()`` is the results JSON's content)."""
    if isinstance(policy, (str, os.PathLike)):
        from consensus_cli.fileio import check_input
        from consensus_cli.policy.composed import load_policy

        policy = load_policy(check_input(policy, "policy", "manifest (.json) or expert file (.st)"), device=device)
    if health_check:
        from consensus_cli.policy.health import health_from_options

        policy.health = health_from_options(True, None)
    task = task or getattr(policy, "task", None)
    if not task:
        raise ConsensusError("the policy does not say which task it was trained on: pass task=")
    if time_limit_s is not None and not time_limit_s > 0:
        raise ConsensusError(f"time_limit_s must be > 0 simulated seconds, got {time_limit_s}")
    env_kwargs = {} if time_limit_s is None else {"time_limit_s": float(time_limit_s)}
    summary, _ = run_rollouts(policy, task=task, episodes=episodes, seed=seed, perturbations=perturbations,
                              workers=workers, env_kwargs=env_kwargs, train_seeds=getattr(policy, "train_seeds", None))
    return summary


def write_video(path, episodes_frames: list[list[np.ndarray]], fps: int = 10) -> None:
    """Write frames (RGB) as an mp4 that browsers play (H.264 where PyAV has it), atomically: the package's one
    video writer, data/interop/video.py."""
    from consensus_cli.data.interop.video import write_mp4

    frames = [f for ep in episodes_frames for f in ep]
    if not frames:
        raise ConsensusError("no frames to write to the video")
    write_mp4(path, frames, fps)


def time_rollouts(policy_path, task: str | None = None, episodes: int = 4, workers: int = 2, *, seed: int = 100_000,
                  env_kwargs: dict | None = None, modes: Sequence[str] = ("pool", "lockstep"),
                  rounds: int = 1, device="cpu") -> dict:
    """Rollout throughput of a policy file in episodes/s, the modes timed back to back in this process.

    Modes: ``serial`` (one episode after another, the reference), ``pool`` (`workers` processes each
    running whole episodes with chunks at batch 1: evaluation as it was before lockstep, i.e.
    ``consensus rollout --workers 2`` before), ``lockstep`` (`workers` envs in lockstep, batched chunks);
    ``lockstep:N`` / ``pool:N`` use N processes instead of `workers`. With ``rounds > 1`` the modes are interleaved and each
    mode's best round is kept. ``device``: where the policy runs (each pool process loads its own copy there).
    Returns {mode: {"episodes_per_s", "wall_s"}, "ratios": {...}, ...}."""
    from consensus_cli.evaluation.lockstep import POLICY_BATCH, POLICY_THREADS
    from consensus_cli.policy.composed import load_policy

    def width(mode: str) -> int:  # "lockstep:4": 4 envs; plain modes: `workers`
        return int(mode.split(":")[1]) if ":" in mode else workers

    bad = [m for m in modes if m.split(":")[0] not in ("serial", "pool", "lockstep")
           or (":" in m and not m.split(":")[1].isdigit())]
    if bad:
        raise ConsensusError(f"unknown rollout mode(s) {bad}: use serial, pool, lockstep or lockstep:N (N envs)")
    policy = load_policy(policy_path, device=device)
    task = task or policy.task
    if not task:
        raise ConsensusError(f"policy '{policy_path}' does not say its task: pass task")
    env_kwargs = dict(env_kwargs or {})
    best: dict[str, float] = {}
    per_seed: dict[str, list] = {}
    for _ in range(max(1, int(rounds))):
        for mode in modes:
            t0 = time.perf_counter()
            if mode.startswith("pool"):
                import functools

                res, _ = pool_rollouts(None, functools.partial(load_policy, str(policy_path), device=str(device)), task=task,
                                       jobs=[(seed + i, False) for i in range(episodes)], perturbations=[],
                                       workers=width(mode), env_kwargs=env_kwargs, batch=1)
            else:
                summary, _ = run_rollouts(policy, task=task, episodes=episodes, seed=seed, env_kwargs=env_kwargs,
                                          workers=1 if mode == "serial" else width(mode))
                res = summary.episodes
            wall = time.perf_counter() - t0
            best[mode] = min(wall, best.get(mode, float("inf")))
            per_seed[mode] = [(r.seed, r.success, r.steps) for r in res]
    out: dict = {m: {"episodes_per_s": episodes / best[m], "wall_s": round(best[m], 2)} for m in modes}
    out["ratios"] = {f"{a}/{b}": out[a]["episodes_per_s"] / out[b]["episodes_per_s"]
                     for a in modes for b in modes if a != b and b.split(":")[0] in ("serial", "pool")}
    out.update({"episodes": episodes, "workers": workers, "task": task, "env_kwargs": env_kwargs,
                "policy_batch": POLICY_BATCH, "policy_threads": POLICY_THREADS, "cpus": os.cpu_count(),
                "per_seed": per_seed})
    return out
