"""Collect scripted demonstrations into a robomimic-layout HDF5 dataset.

Seeds are tried in order ``seed, seed+1, ...``; successful episodes are kept until ``episodes`` of
them exist (at most ``2 * episodes + 10`` seeds are tried). Workers run seeds in spawned processes
and results are put back in seed order, so a parallel collection equals a serial one.
The dataset's ``env_args`` hold the task, the env overrides, the full task / sim configs and the
tried seed range (``collection_seeds``), which ``consensus rollout`` uses to refuse overlapping
evaluation seeds.

Recovery demonstrations (an extension, off by default): with ``perturbations`` (the rollout
perturbation specs, e.g. ``snatch``) a fraction of the seeds, chosen by the seed alone, run under
them, so the dataset shows the scripted expert recovering (after a snatch: feel the empty grasp,
move on, search the slots again from the first). Each episode's attrs say whether it was perturbed
and what happened; ``env_args`` record the specs and the fraction.
"""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import dataclass
from typing import Callable

from consensus_cli.errors import ConsensusError

_W: dict = {}


def _init(task: str, env_kwargs: dict, perturbations: tuple = (), fraction: float = 1.0, env=None) -> None:
    """This process's env (made here unless given) and, for recovery demonstrations, its perturbed view."""
    from consensus_cli.sim import make_env
    from consensus_cli.sim.perturbations import apply_perturbations

    _W["env"] = env if env is not None else make_env(task, **env_kwargs)
    _W["perturbed"] = apply_perturbations(_W["env"], list(perturbations)) if perturbations else None
    _W["fraction"] = fraction


def perturbed_seed(seed: int, fraction: float) -> bool:
    """Whether seed ``seed`` is a recovery demonstration: a fixed draw per seed, independent of workers."""
    import numpy as np

    return bool(np.random.default_rng([int(seed), 0x5EED]).random() < fraction)


def _run(seed: int) -> dict:
    from consensus_cli.sim.scripted import run_expert_episode

    perturbed = _W.get("perturbed") is not None and perturbed_seed(seed, _W["fraction"])
    out = run_expert_episode(_W["perturbed"] if perturbed else _W["env"], seed, record=True)
    info = out.pop("info", None) or {}
    if _W.get("perturbed") is not None:
        events = [f"step {e['step']}: {e['event']}" for e in info.get("perturbation_events", [])]
        out["expert_stats"] = {**out["expert_stats"], "perturbed": perturbed, "perturbation_events": events}
    return out


def check_collect_perturbations(perturbations, fraction: float, name: Callable[[str], str] = str) -> list[str]:
    """The recovery-demonstration specs, validated (parsed like rollout's ``-p``); returns them as given.
    An error names them as ``name`` does ``perturbations`` and ``perturb_fraction`` (collect_demos' parameters;
    the CLI passes its flags, a recipe its fields)."""
    from consensus_cli.sim.perturbations import parse_perturbations

    specs = [str(s) for s in (perturbations or ())]
    if not specs:
        return []
    if not 0.0 < fraction <= 1.0:
        raise ConsensusError(f"{name('perturb_fraction')} must be in (0, 1], got {fraction}")
    for pz in parse_perturbations(specs):
        if pz.kind == "reposition":
            raise ConsensusError(f"{name('perturbations')} reposition carries the robot from one episode into the "
                                 "next, but collection runs every seed on its own: use snatch, occlude-camera or a noise")
    return specs


@dataclass
class CollectResult:
    episodes: list  # consensus_cli.data.dataset.Episode, in seed order
    tried: list[int]
    failed: list[int]
    env_args: dict


def collect_demos(task: str, episodes: int, seed: int = 0, *, workers: int = 1, env_kwargs: dict | None = None,
                  progress: Callable[[int, bool], None] | None = None, perturbations=None,
                  perturb_fraction: float = 0.25, name: Callable[[str], str] = str) -> CollectResult:
    """Run the scripted expert until `episodes` successful demonstrations exist; with ``perturbations``,
    ``perturb_fraction`` of the seeds run under them (recovery demonstrations). An error (and the note that
    caps `workers`) names a parameter as ``name(key)`` does (the CLI passes its flags' spelling)."""
    from consensus_cli.data.dataset import Episode
    from consensus_cli.sim import canonical_task, make_env

    if episodes < 1:
        raise ConsensusError(f"{name('episodes')} must be >= 1, got {episodes}")
    from consensus_cli.procs import cap_workers, worker_initializer

    workers = cap_workers(workers, episodes, flag=name("workers"), what="episodes to collect")
    if seed < 0:
        raise ConsensusError(f"{name('seed')} must be >= 0, got {seed}")
    task = canonical_task(task)
    specs = check_collect_perturbations(perturbations, perturb_fraction, name=name)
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
            pool = mp.get_context("spawn").Pool(workers, initializer=worker_initializer(_init),
                                                initargs=(task, env_kwargs, tuple(specs), perturb_fraction))
        else:
            _init(task, env_kwargs, tuple(specs), perturb_fraction, env=env)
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
        for k in ("env", "perturbed", "fraction"):
            _W.pop(k, None)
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
    if specs:
        env_args["recovery_perturbations"] = {"specs": specs, "fraction": float(perturb_fraction),
                                              "kept_perturbed": sum(bool(r["expert_stats"]["perturbed"]) for r in kept)}
    probe.close()
    if workers == 1:
        env.close()
    return CollectResult(eps, tried, failed, env_args)
