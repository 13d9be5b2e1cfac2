"""Collect scripted demonstrations into a robomimic-layout HDF5 dataset.

Seeds are tried in order ``seed, seed+1, ...``; successful episodes are kept until ``episodes`` of
them exist (at most ``2 * episodes + 10`` seeds are tried). Workers run seeds in spawned processes
and results are put back in seed order, so a parallel collection equals a serial one.
The dataset's ``env_args`` hold the task, the env overrides, the full task / sim configs and the
tried seed range (``collection_seeds``), which ``consensus rollout`` uses to refuse overlapping
evaluation seeds.
"""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import dataclass
from typing import Callable

from consensus_cli.errors import ConsensusError

_W: dict = {}


def _init(task: str, env_kwargs: dict) -> None:
    from consensus_cli.sim import make_env

    _W["env"] = make_env(task, **env_kwargs)


def _run(seed: int) -> dict:
    from consensus_cli.sim.scripted import run_expert_episode

    out = run_expert_episode(_W["env"], seed, record=True)
    out.pop("info", None)
    return out


@dataclass
class CollectResult:
    episodes: list  # consensus_cli.data.dataset.Episode, in seed order
    tried: list[int]
    failed: list[int]
    env_args: dict


def collect_demos(task: str, episodes: int, seed: int = 0, *, workers: int = 1, env_kwargs: dict | None = None,
                  progress: Callable[[int, bool], None] | None = None) -> CollectResult:
    """Run the scripted expert until `episodes` successful demonstrations exist."""
    from consensus_cli.data.dataset import Episode
    from consensus_cli.sim import canonical_task, make_env

    if episodes < 1:
        raise ConsensusError(f"--episodes must be >= 1, got {episodes}")
    if workers < 1:
        raise ConsensusError(f"--workers must be >= 1, got {workers}")
    if seed < 0:
        raise ConsensusError(f"--seed must be >= 0, got {seed}")
    task = canonical_task(task)
    env_kwargs = dict(env_kwargs or {})
    env = make_env(task, **env_kwargs)
    max_tries = 2 * episodes + 10
    kept: list[dict] = []
    tried: list[int] = []
    failed: list[int] = []
    next_seed = seed
    pool = None
    try:
        if workers > 1:
            env.close()
            pool = mp.get_context("spawn").Pool(workers, initializer=_init, initargs=(task, env_kwargs))
        else:
            _W["env"] = env
        while len(kept) < episodes and len(tried) < max_tries:
            need = episodes - len(kept)
            batch = list(range(next_seed, next_seed + min(need, max_tries - len(tried))))
            next_seed += len(batch)
            results = pool.imap(_run, batch, chunksize=1) if pool else map(_run, batch)
            for s, r in zip(batch, results):
                tried.append(s)
                if r["success"]:
                    kept.append(r)
                else:
                    failed.append(s)
                if progress:
                    progress(s, r["success"])
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        _W.pop("env", None)
    if len(kept) < episodes:
        raise ConsensusError(
            f"only {len(kept)} of {len(tried)} scripted episodes succeeded (wanted {episodes}); check the env options"
        )
    kept = sorted(kept, key=lambda r: r["seed"])[:episodes]
    eps = [
        Episode(obs=r["obs"], actions=r["actions"], rewards=r["rewards"], dones=r["dones"], states=r["states"],
                attrs={"seed": int(r["seed"]), "completion_time_s": float(r["completion_time_s"]), **r["expert_stats"]})
        for r in kept
    ]
    probe = make_env(task, **env_kwargs)
    env_args = {
        "env_name": task,
        "env_kwargs": env_kwargs,
        "config": probe.env_args(),
        "collection_seeds": {"start": int(seed), "stop": int(next_seed)},
        "kept_seeds": [int(r["seed"]) for r in kept],
        "control_hz": 1.0 / probe.sim.control_dt_s,
        "action": "absolute TCP position (3), 6-D rotation (first two columns of R, 6), gripper 0=open..1=closed (1)",
    }
    probe.close()
    if workers == 1:
        env.close()
    return CollectResult(eps, tried, failed, env_args)
