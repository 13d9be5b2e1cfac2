"""`consensus bench`: what every experiment waits on, measured in one run.

- Chunk latency (one action chunk, batch 1, one torch thread) of a single expert and of the composed policy,
  both on the stacked path, and of the composed policy on the reference path (the plain per-sub-policy loop,
  which is how every chunk was computed before the stacked path); DDIM-16 against DDPM-100. The variants are
  timed interleaved on the same observation history, so background load hits all of them alike, and the
  report gives ratios measured in this run.
- Real-time factor: the composed chunk's latency with every core's torch threads, over the robot time the
  chunk covers (n_action_steps control steps, 0.8 s at 8 x 10 Hz); below 1 the policy keeps up with the robot.
- Env steps/s with both cameras and both pads; rollout episodes/s serial against lockstep (when asked);
  training samples/s per modality (one optimizer step: loss, backward, clipping, AdamW); peak RSS.

Without --policy / --single the bench builds randomly initialised experts of the default size for the
simulator's observation shapes (their speed does not depend on their training).
"""

from __future__ import annotations

import os
import resource
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from consensus_cli.errors import ConsensusError
from consensus_cli.procs import torch_threads


def zero_history(policy) -> dict[str, np.ndarray]:
    """A (n_obs_steps, ...) observation history of zeros for every key the policy reads."""
    from consensus_cli.data.keys import is_image_key

    hist = {}
    for e in policy.experts:
        for k, shape in e.obs_shapes.items():
            if k in policy.obs_keys or k == "robot_state":
                dtype = np.uint8 if is_image_key(k) else np.float32
                hist[k] = np.zeros((policy.n_obs_steps, *shape), dtype)
    return hist


def build_default_policies(workdir: Path, size: str = "small", seed: int = 0, gate=None) -> tuple[Path, Path]:
    """Randomly initialised rgb and tactile experts (K = 2) of ``size`` for the simulator's shapes, composed
    0.5/0.5 (policy.json, with the silence ``gate`` if given), and the rgb expert alone (rgb.st)."""
    from consensus_cli.policy.expert_file import load_expert, save_expert
    from consensus_cli.policy.manifest import write_manifest

    shapes = _train_shapes()
    files = []
    for i, m in enumerate(("rgb", "tactile")):
        path = workdir / f"{m}.st"
        save_expert(path, build_expert(m, 2, size, shapes[m], seed=seed + i),
                    {"task": "occluded_marker", "note": "bench: random init"})
        files.append(load_expert(path))
    manifest = workdir / "policy.json"
    write_manifest(manifest, files, weights=[0.5, 0.5], gate=gate)
    return manifest, workdir / "rgb.st"


@dataclass(frozen=True)
class ChunkVariant:
    """One way of sampling a chunk: a policy, on the stacked or the reference path, with a sampler."""

    policy: object
    reference: bool = False
    sampler: object = None  # None: the policy's own


def time_chunks(variants: dict[str, ChunkVariant], repeats: int, seed: int = 0) -> dict[str, list[float]]:
    """Seconds per predict_chunk for each variant, interleaved, after one warm-up call each."""
    hists = {n: zero_history(v.policy) for n, v in variants.items()}

    def once(n: str, g: torch.Generator) -> float:
        v = variants[n]
        kept = v.policy.sampler
        v.policy.sampler = v.sampler or kept
        try:
            t0 = time.perf_counter()
            v.policy.predict_chunk(hists[n], generator=g, reference=v.reference)
            return time.perf_counter() - t0
        finally:
            v.policy.sampler = kept

    gen = lambda n, s: torch.Generator(device=variants[n].policy.device).manual_seed(s)  # noqa: E731  (the sampler's device)
    for n in variants:
        once(n, gen(n, seed))
    times: dict[str, list[float]] = {n: [] for n in variants}
    for r in range(repeats):
        for n in variants:
            times[n].append(once(n, gen(n, seed + r)))  # predict_chunk returns numpy: the GPU has finished
    return times


def _train_shapes() -> dict[str, dict[str, tuple]]:
    """modality -> {obs key: shape} an expert of it reads (its own keys and the robot state, which joins
    every modality), as the simulator records them with its default settings."""
    from consensus_cli.data.keys import ROBOT_STATE_KEY, key_kind
    from consensus_cli.sim.env import SimConfig

    by_kind: dict[str, dict[str, tuple]] = {}
    shapes = SimConfig().observation_shapes()
    for k, shape in shapes.items():
        by_kind.setdefault(key_kind(k), {})[k] = shape
    return {m: {**by_kind[m], ROBOT_STATE_KEY: shapes[ROBOT_STATE_KEY]} for m in ("rgb", "tactile", "pointcloud")}


def random_batch(shapes: dict[str, tuple], cfg, batch_size: int, rng: np.random.Generator) -> dict:
    """A batch of random observations (uint8 images, [0, 1] floats elsewhere) and actions in [-1, 1]."""
    from consensus_cli.data.keys import is_image_key

    obs = {}
    for k, shape in shapes.items():
        full = (batch_size, cfg.n_obs_steps, *shape)
        obs[k] = (rng.integers(0, 256, full, dtype=np.uint8) if is_image_key(k)
                  else rng.random(full, dtype=np.float32))
    act = rng.uniform(-1, 1, (batch_size, cfg.horizon, cfg.action_dim)).astype(np.float32)
    return {"obs": {k: torch.from_numpy(v) for k, v in obs.items()}, "action": torch.from_numpy(act)}


def build_expert(modality: str, K: int, size: str, shapes: dict[str, tuple], seed: int = 0) -> torch.nn.Module:
    """A randomly initialised expert of the default views for observations of these shapes."""
    from consensus_cli.diffusion import NoiseSchedule
    from consensus_cli.policy.config import ExpertConfig
    from consensus_cli.policy.expert import ModalityExpert
    from consensus_cli.training.train_expert import select_obs_keys

    cfg = ExpertConfig.with_size(size, modality=modality, obs_keys=select_obs_keys(modality, list(shapes), "the simulator"),
                                 num_subpolicies=K)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return ModalityExpert(cfg, shapes, None, NoiseSchedule())


def random_inputs(expert, shapes: dict[str, tuple], batch_size: int, seed: int = 0) -> tuple[dict, torch.Tensor]:
    """Random observations of the keys the expert reads, and actions, as one training batch."""
    b = random_batch({k: shapes[k] for k in expert.obs_keys}, expert.cfg, batch_size, np.random.default_rng(seed))
    return b["obs"], b["action"]


def training_step_fn(expert, obs: dict, act: torch.Tensor, noise_draws: int) -> Callable[[], None]:
    """One optimizer step as the trainer takes it (loss, backward, clipping, AdamW), as a callable, on the
    device of `act` (the expert and `obs` are there too)."""
    from consensus_cli.training.trainer import TrainConfig

    clip = TrainConfig().grad_clip  # the trainer's clipping, not a copy of its number
    opt = torch.optim.AdamW(expert.parameters(), lr=1e-4, foreach=True)
    gen = torch.Generator(device=act.device).manual_seed(0)

    def step():
        expert.train()
        opt.zero_grad(set_to_none=True)
        loss, _ = expert.loss(obs, act, gen, draws=noise_draws)
        loss.backward()
        if clip:
            torch.nn.utils.clip_grad_norm_(expert.parameters(), clip)
        opt.step()
        if act.device.type == "cuda":
            torch.cuda.synchronize(act.device)  # the step's time, not its launch

    return step


def time_training(modalities=("rgb", "tactile"), size: str = "small", batch_size: int = 32, steps: int = 3,
                  K: int = 2, seed: int = 0, device="cpu", name: Callable[[str], str] = str) -> dict[str, dict]:
    """Samples/s of expert training steps per modality (one warm-up step, then `steps` timed ones), each the
    trainer's step: loss, backward, gradient clipping, AdamW. An error names a parameter as ``name(key)`` does
    (run_bench passes its own parameters' names, the CLI its flags)."""
    known = _train_shapes()
    unknown = [m for m in modalities if m not in known]
    if unknown:
        raise ConsensusError(f"{name('modalities')}: {unknown} not benchmarked; choose from {sorted(known)}")
    if steps < 1 or batch_size < 1:
        raise ConsensusError(f"{name('steps')} and {name('batch_size')} must be >= 1, got {steps} and {batch_size}")
    out = {}
    for m in modalities:
        shapes = known[m]
        expert = build_expert(m, K, size, shapes, seed=seed)
        obs, act = random_inputs(expert, shapes, batch_size, seed=seed)
        expert, act = expert.to(device), act.to(device)
        obs = {k: v.to(device) for k, v in obs.items()}
        step = training_step_fn(expert, obs, act, noise_draws=1)
        times = []
        for i in range(steps + 1):
            t0 = time.perf_counter()
            step()
            if i > 0:  # the first step warms up allocators
                times.append(time.perf_counter() - t0)
        med = statistics.median(times)
        out[m] = {"size": size, "K": K, "batch_size": batch_size, "median_s_per_step": round(med, 4),
                  "samples_per_s": round(batch_size / med, 1)}
    return out


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


def run_bench(task: str = "occluded_marker", policy: str | os.PathLike | None = None,
              single: str | os.PathLike | None = None, env_steps: int = 200, repeats: int = 5,
              seed: int = 0, train_modalities=("rgb", "tactile"), train_size: str = "small",
              train_batch_size: int = 32, train_steps: int = 3, size: str = "small", threads: int | None = None,
              ddpm_repeats: int = 1, rollout_episodes: int = 0, rollout_workers: int = 2,
              baseline: dict | None = None, device="cpu", name: Callable[[str], str] = str) -> dict:
    """Everything in the module docstring, as one dict. ``threads``: torch threads for the real-time factor
    (default: one per core); ``train_steps = 0`` / ``rollout_episodes = 0`` / ``ddpm_repeats = 0`` skip those
    parts; ``baseline``: an earlier run's result, whose chunk latencies this run's are divided by; ``device``:
    where the chunks, the rollouts' policy and the training steps run (auto, cpu, cuda[:N], mps; envs on the CPU).
    An error names a parameter as ``name(key)`` does (the CLI passes its flags' spelling)."""
    from consensus_cli.diffusion import SamplerConfig
    from consensus_cli.policy.composed import load_policy
    from consensus_cli.sim import benchmark_env, canonical_task, task_configs

    if (policy is None) != (single is None):
        raise ConsensusError(f"give both {name('policy')} (a manifest) and {name('single')} (an expert file), or "
                             "neither to bench randomly initialised default experts")
    for key, v, lo in (("repeats", repeats, 1), ("env_steps", env_steps, 1), ("ddpm_repeats", ddpm_repeats, 0),
                       ("rollout_episodes", rollout_episodes, 0), ("rollout_workers", rollout_workers, 1)):
        if v < lo:
            raise ConsensusError(f"{name(key)} must be >= {lo}, got {v}")
    threads = threads or os.cpu_count() or 1
    if threads < 1:
        raise ConsensusError(f"{name('threads')} must be >= 1, got {threads}")
    from consensus_cli.devices import resolve_device

    dev = resolve_device(device)
    task = canonical_task(task)
    result: dict = {"task": task, "cpu_count": os.cpu_count(), "torch_version": torch.__version__}
    if dev.type != "cpu":  # only then, so CPU results keep their keys
        result["device"] = str(dev) + (f" ({torch.cuda.get_device_name(dev)})" if dev.type == "cuda" else "")
    env = benchmark_env(steps=env_steps, task=task, seed=seed)
    result["env"] = {k: round(v, 4) if isinstance(v, float) else v for k, v in env.items()}
    with tempfile.TemporaryDirectory(prefix="consensus-bench-") as tmp:
        source = "given"
        if policy is None:
            policy, single = build_default_policies(Path(tmp), size, seed)
            source = f"randomly initialised {size} rgb and tactile experts (K = 2) for the simulator's shapes"
        composed, alone = load_policy(policy, device=dev), load_policy(single, device=dev)
        if alone.sampler != composed.sampler:  # compare composition, not sampler settings
            result["note"] = (f"single expert sampled with the composed policy's sampler ({composed.sampler.kind} "
                              f"{composed.sampler.steps}) instead of its default ({alone.sampler.kind} {alone.sampler.steps})")
            alone.sampler = composed.sampler
        ddpm = SamplerConfig("ddpm", composed.schedule.num_train_steps)
        with torch_threads(1):
            times = time_chunks({"single": ChunkVariant(alone), "composed": ChunkVariant(composed),
                                 "composed_reference": ChunkVariant(composed, reference=True)}, repeats, seed)
            if ddpm_repeats:
                times.update(time_chunks({"composed_ddpm": ChunkVariant(composed, sampler=ddpm)}, ddpm_repeats, seed))
        with torch_threads(threads):
            rt = time_chunks({"composed": ChunkVariant(composed)}, repeats, seed)["composed"]
        if rollout_episodes:
            from consensus_cli.evaluation.rollout import time_rollouts

            ro = time_rollouts(policy, task, rollout_episodes, rollout_workers, modes=("serial", "pool", "lockstep"),
                               seed=seed + 100_000, device=dev)
            ro.pop("per_seed", None)
            result["rollout"] = ro
    if train_steps > 0 and train_modalities:
        result["training"] = time_training(train_modalities, train_size, train_batch_size, train_steps, seed=seed,
                                           device=dev, name=lambda key: name("train_" + key))
    med = {n: statistics.median(v) for n, v in times.items()}
    sampler_of = {"composed_ddpm": ddpm}
    chunks = {}
    for n, t in times.items():
        p = alone if n == "single" else composed
        smp = sampler_of.get(n, p.sampler)
        chunks[n] = {"experts": list(p.modalities), "subpolicies": sum(len(e.subpolicies) for e in p.experts),
                     "parameters": p.parameters,
                     "path": "reference" if n.endswith("_reference") else "stacked",
                     "sampler": f"{smp.kind} {smp.steps if smp.kind == 'ddim' else composed.schedule.num_train_steps}",
                     "median_s_per_chunk": round(med[n], 5), "min_s_per_chunk": round(min(t), 5),
                     "s_per_chunk": [round(x, 5) for x in t]}
    _, sim_cfg = task_configs(task)
    robot_s = composed.n_action_steps * sim_cfg.control_dt_s
    rt_med = statistics.median(rt)
    result.update({
        "policies_source": source, "policies": {"composed": str(policy), "single": str(single)},
        "repeats": repeats, "chunks": chunks,
        "ratios": {
            "composed_vs_single": round(med["composed"] / med["single"], 3),
            "reference_vs_stacked": round(med["composed_reference"] / med["composed"], 3),
            **({"ddpm_vs_ddim": round(med["composed_ddpm"] / med["composed"], 3)} if "composed_ddpm" in med else {}),
            "subpolicies_composed_vs_single": round(chunks["composed"]["subpolicies"] / chunks["single"]["subpolicies"], 3),
        },
        "realtime": {"threads": threads, "median_s_per_chunk": round(rt_med, 5), "robot_s_per_chunk": robot_s,
                     "factor": round(rt_med / robot_s, 4)},
        "peak_rss_mb": round(peak_rss_mb(), 1),
    })
    if baseline is not None:
        result["vs_baseline"] = compare_to_baseline(result, baseline, name)
    return result


def compare_to_baseline(result: dict, baseline: dict, name: Callable[[str], str] = str) -> dict:
    """Baseline chunk latency / this run's, per variant both have (above 1: faster now), and the env speed-up."""
    try:
        old = {n: float(c["median_s_per_chunk"]) for n, c in baseline.get("chunks", {}).items()}
        out = {f"{n}_speedup": round(old[n] / c["median_s_per_chunk"], 3) for n, c in result["chunks"].items() if n in old}
        if "env" in baseline:
            out["env_steps_per_s_ratio"] = round(result["env"]["steps_per_s"] / float(baseline["env"]["steps_per_s"]), 3)
    except (TypeError, ValueError, KeyError, AttributeError, ZeroDivisionError) as e:
        raise ConsensusError(f"the {name('baseline')} file is not a `consensus bench --out` result ({e!r}); "
                             "give a file that an earlier bench run wrote") from None
    return out
