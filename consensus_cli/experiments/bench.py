"""`consensus bench`: env throughput with all sensors, and the cost of composition.

The composed policy samples with N experts x K sub-policies per denoising step, so one chunk costs
about sum_i K_i forward passes where a single expert costs K_1. Both are timed in the same process,
interleaved (so background load hits both alike), on the same observation history; the report is the
ratio composed / single, plus the absolute medians and the process's peak RSS.

Training throughput (samples/s of one optimizer step: loss, backward, clipping, AdamW) is timed per modality on
random observations of the simulator's shapes, for the network size and batch the recipes use, so a
recipe's step counts can be sized to a CPU budget before it is run.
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


def build_random_policies(workdir: Path) -> tuple[Path, Path]:
    """Tiny rgb and tactile experts (one training step on synthetic data) composed 0.5/0.5, and the rgb one alone."""
    from consensus_cli.data.synthetic import SyntheticConfig, write_synthetic
    from consensus_cli.policy.expert_file import load_expert
    from consensus_cli.policy.manifest import write_manifest
    from consensus_cli.training.train_expert import train_expert
    from consensus_cli.training.trainer import TrainConfig

    data = workdir / "synthetic.h5"
    write_synthetic(data, SyntheticConfig(sources={"rgb_left": "a", "rgb_right": "a", "tactile_left": "b",
                                                   "tactile_right": "b"}, n_demos=4, length=20), seed=0)
    files = []
    for m in ("rgb", "tactile"):
        p = workdir / f"{m}.st"
        train_expert(data, m, p, size="tiny", train_cfg=TrainConfig(steps=1, batch_size=4, seed=0), show_progress=False)
        Path(str(p) + ".state").unlink(missing_ok=True)
        files.append(load_expert(p))
    manifest = workdir / "policy.json"
    write_manifest(manifest, files, weights=[0.5, 0.5])
    return manifest, workdir / "rgb.st"


def time_chunks(policies: dict, repeats: int, seed: int = 0) -> dict[str, list[float]]:
    """Seconds per predict_chunk for each policy, interleaved, after one warm-up call each."""
    hists = {n: zero_history(p) for n, p in policies.items()}
    times: dict[str, list[float]] = {n: [] for n in policies}
    for n, p in policies.items():
        p.predict_chunk(hists[n], generator=torch.Generator().manual_seed(seed))
    for r in range(repeats):
        for n, p in policies.items():
            g = torch.Generator().manual_seed(seed + r)
            t0 = time.perf_counter()
            p.predict_chunk(hists[n], generator=g)
            times[n].append(time.perf_counter() - t0)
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


@dataclass(frozen=True)
class NetSpec:
    """What a training step's cost depends on (not the name, seed, learning rate or step count)."""

    modality: str
    K: int
    size: str
    fusion: str
    views: str
    state_fields: tuple[str, ...]


def build_expert(net: NetSpec, shapes: dict[str, tuple], where: str, seed: int = 0) -> torch.nn.Module:
    """A randomly initialised expert of this configuration for observations of these shapes."""
    from consensus_cli.diffusion import NoiseSchedule
    from consensus_cli.policy.config import ExpertConfig
    from consensus_cli.policy.expert import ModalityExpert
    from consensus_cli.training.train_expert import select_obs_keys

    keys = select_obs_keys(net.modality, list(shapes), where)
    cfg = ExpertConfig.with_size(net.size, modality=net.modality, obs_keys=keys, num_subpolicies=net.K,
                                 views=net.views, fusion=net.fusion, state_fields=net.state_fields)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return ModalityExpert(cfg, shapes, None, NoiseSchedule())


def random_inputs(expert, shapes: dict[str, tuple], batch_size: int, seed: int = 0) -> tuple[dict, torch.Tensor]:
    """Random observations of the keys the expert reads, and actions, as one training batch."""
    b = random_batch({k: shapes[k] for k in expert.obs_keys}, expert.cfg, batch_size, np.random.default_rng(seed))
    return b["obs"], b["action"]


def training_step_fn(expert, obs: dict, act: torch.Tensor, noise_draws: int) -> Callable[[], None]:
    """One optimizer step as the trainer takes it (loss, backward, clipping, AdamW), as a callable."""
    from consensus_cli.training.trainer import TrainConfig

    clip = TrainConfig().grad_clip  # the trainer's clipping, not a copy of its number
    opt = torch.optim.AdamW(expert.parameters(), lr=1e-4, foreach=True)
    gen = torch.Generator().manual_seed(0)

    def step():
        expert.train()
        opt.zero_grad(set_to_none=True)
        loss, _ = expert.loss(obs, act, gen, draws=noise_draws)
        loss.backward()
        if clip:
            torch.nn.utils.clip_grad_norm_(expert.parameters(), clip)
        opt.step()

    return step


def time_training(modalities=("rgb", "tactile"), size: str = "small", batch_size: int = 32, steps: int = 3,
                  K: int = 2, seed: int = 0) -> dict[str, dict]:
    """Samples/s of expert training steps per modality (one warm-up step, then `steps` timed ones), each the
    trainer's step: loss, backward, gradient clipping, AdamW."""
    known = _train_shapes()
    unknown = [m for m in modalities if m not in known]
    if unknown:
        raise ConsensusError(f"--train-modalities: {unknown} not benchmarked; choose from {sorted(known)}")
    if steps < 1 or batch_size < 1:
        raise ConsensusError(f"--train-steps and --train-batch-size must be >= 1, got {steps} and {batch_size}")
    out = {}
    for m in modalities:
        shapes = known[m]
        expert = build_expert(NetSpec(m, K, size, "none", "modality", ()), shapes, "the simulator", seed=seed)
        obs, act = random_inputs(expert, shapes, batch_size, seed=seed)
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
              train_batch_size: int = 32, train_steps: int = 3) -> dict:
    """Env steps/s, time per chunk of `policy` (manifest) vs `single` (expert file), their ratio, training
    samples/s per modality (``train_steps = 0`` skips it), peak RSS."""
    from consensus_cli.networks import count_parameters
    from consensus_cli.policy.composed import load_policy
    from consensus_cli.sim import benchmark_env, canonical_task

    if (policy is None) != (single is None):
        raise ConsensusError("give both --policy (a manifest) and --single (an expert file), or neither to bench tiny random ones")
    if repeats < 1:
        raise ConsensusError(f"--repeats must be >= 1, got {repeats}")
    if env_steps < 1:
        raise ConsensusError(f"--env-steps must be >= 1, got {env_steps}")
    task = canonical_task(task)
    result: dict = {"task": task, "torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count()}
    env = benchmark_env(steps=env_steps, task=task, seed=seed)
    result["env"] = {k: round(v, 4) if isinstance(v, float) else v for k, v in env.items()}
    with tempfile.TemporaryDirectory(prefix="consensus-bench-") as tmp:
        source = "given"
        if policy is None:
            policy, single = build_random_policies(Path(tmp))
            source = "tiny random experts on synthetic data (1 training step)"
        composed, alone = load_policy(policy), load_policy(single)
        if alone.sampler != composed.sampler:  # compare composition, not sampler settings
            result["note"] = (f"single expert sampled with the composed policy's sampler ({composed.sampler.kind} "
                              f"{composed.sampler.steps}) instead of its default ({alone.sampler.kind} {alone.sampler.steps})")
            alone.sampler = composed.sampler
        times = time_chunks({"composed": composed, "single": alone}, repeats, seed)
    if train_steps > 0 and train_modalities:
        result["training"] = time_training(train_modalities, train_size, train_batch_size, train_steps, seed=seed)
    med = {n: statistics.median(v) for n, v in times.items()}
    info = {}
    for n, p in (("composed", composed), ("single", alone)):
        info[n] = {"path": str(policy if n == "composed" else single), "experts": list(p.modalities),
                   "subpolicies": sum(len(e.subpolicies) for e in p.experts),
                   "parameters": int(sum(count_parameters(e) for e in p.experts)
                                     + (count_parameters(p.router) if p.router is not None else 0)),
                   "sampler": f"{p.sampler.kind} {p.sampler.steps}",
                   "median_s_per_chunk": round(med[n], 5), "min_s_per_chunk": round(min(times[n]), 5),
                   "s_per_chunk": [round(t, 5) for t in times[n]]}
    result.update({
        "policies_source": source, "repeats": repeats, "policies": info,
        "ratio_composed_vs_single": round(med["composed"] / med["single"], 3),
        "subpolicy_ratio": round(info["composed"]["subpolicies"] / info["single"]["subpolicies"], 3),
        "peak_rss_mb": round(peak_rss_mb(), 1),
    })
    return result
