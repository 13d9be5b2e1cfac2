"""Offline action error: how close a policy's sampled chunks are to the demonstrations, without a simulator.

For windows drawn (seeded) from a dataset split, the policy samples one chunk from each observation
history; the executed part of the chunk (the n_action_steps actions from the current step) is compared
with the demonstrated actions: mean / median / 90th percentile end-effector position error in metres,
and mean absolute gripper-command error. A policy that holds still scores the "hold" baseline, printed
alongside: the distance from the current commanded position to the demonstrated ones. This is the cheap
check to run before spending rollouts (e.g. to compare samplers), not a substitute for them.
"""

from __future__ import annotations

import os
from dataclasses import asdict

import numpy as np
import torch

from consensus_cli.data.dataset import DemoDataset
from consensus_cli.data.keys import ACTION_LAYOUT
from consensus_cli.data.sampler import WindowSampler
from consensus_cli.diffusion import SamplerConfig
from consensus_cli.errors import ConsensusError
from consensus_cli.policy.composed import load_policy


def offline_action_error(policy_path: str | os.PathLike, data: str | os.PathLike, *, split: str = "valid",
                         windows: int = 64, seed: int = 0, sampler: SamplerConfig | None = None,
                         batch_size: int = 64) -> dict:
    if windows < 1 or batch_size < 1:
        raise ConsensusError(f"--windows and --batch-size must be >= 1, got {windows} and {batch_size}")
    policy = load_policy(policy_path)
    if sampler is not None:
        policy.sampler = sampler
    with DemoDataset(data) as ds:
        names = ds.split(split)
        if not names:
            raise ConsensusError(f"dataset '{data}' has no episodes in split '{split}': use --split train or valid")
        missing = [k for k in policy.obs_keys if k not in ds.obs_shapes]
        if missing:
            raise ConsensusError(f"dataset '{data}' lacks observations {missing} that the policy reads")
        eps = [ds.read_episode(n, policy.obs_keys) for n in names]
    n_obs, n_act = policy.n_obs_steps, policy.n_action_steps
    ws = WindowSampler(eps, policy.obs_keys, policy.horizon, n_obs, n_act)
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(ws), size=min(windows, len(ws)), replace=False))
    gen = torch.Generator().manual_seed(seed)
    pos_err, grip_err, hold_err = [], [], []
    p0, p1 = ACTION_LAYOUT["ee_pos"]
    g0, g1 = ACTION_LAYOUT["gripper"]
    for start in range(0, len(idx), batch_size):
        b = ws.batch(idx[start:start + batch_size])
        pred = policy.predict_chunk(b["obs"], generator=gen).actions
        gt = b["action"]
        sl = slice(n_obs - 1, n_obs - 1 + n_act)  # the actions executed from the current step on
        pos_err.append(np.linalg.norm(pred[:, sl, p0:p1] - gt[:, sl, p0:p1], axis=-1).ravel())
        grip_err.append(np.abs(pred[:, sl, g0:g1] - gt[:, sl, g0:g1]).ravel())
        hold_err.append(np.linalg.norm(gt[:, n_obs - 1:n_obs, p0:p1] - gt[:, sl, p0:p1], axis=-1).ravel())
    pe, ge, he = (np.concatenate(x) for x in (pos_err, grip_err, hold_err))
    return {"policy": str(policy_path), "data": str(data), "split": split, "windows": int(len(idx)), "seed": seed,
            "sampler": asdict(policy.sampler), "n_action_steps": n_act,
            "position_error_m": {"mean": float(pe.mean()), "median": float(np.median(pe)), "p90": float(np.quantile(pe, 0.9))},
            "gripper_error": float(ge.mean()), "hold_baseline_m": float(he.mean())}
