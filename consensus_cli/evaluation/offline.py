"""Offline action error: how close a policy's sampled chunks are to the demonstrations, without a simulator.

For windows drawn (seeded) from a dataset split, the policy samples one chunk from each observation
history; the executed part of the chunk (the n_action_steps actions from the current step) is compared
with the demonstrated actions: mean / median / 90th percentile end-effector position error in metres,
and mean absolute gripper-command error. A policy that holds still scores the "hold" baseline, printed
alongside: the distance from the current commanded position to the demonstrated ones. This is the cheap
check to run before spending rollouts (e.g. to compare samplers), not a substitute for them.

Grasp decisions. Position error averages over every window, and the few windows where a grasp is kept or
dropped barely move it. Yet those windows decide manipulation tasks. So the gripper command is also scored
on the windows around the end of each closed run in the demonstrations (command > 0.5). That is every
current step from the first one whose executed actions reach the decision (the release, or the first move
while closed, e.g. the lift) to the run's end. Runs are *released* when the demonstration opens again, and
*held* when it stays closed to the end of the episode (the final grasp). For each kind the report gives the fraction of executed actions the policy
commands open, next to the demonstrations' fraction. A policy that drops what it should lift shows a high
predicted-open fraction on held runs.

Orientation, and the first chunk of each episode. The orientation error is the geodesic angle (degrees)
between the sampled and the demonstrated gripper rotation. It is also scored on each episode's first
window alone, next to what holding the start orientation would score there. A scripted expert that turns
the gripper to its target in the first action leaves one window per episode where the target must be read
from the scene; in every later window the current orientation (robot state) is the answer. A policy that
copies its state scores well over all windows but near the "hold" baseline on the first ones, and then
keeps the wrong orientation for the whole episode: the copycat cue that `--state-fields ee_pos,gripper_width`
removes (README, "Training options for a CPU budget").
"""

from __future__ import annotations

import os
from dataclasses import asdict
from typing import Callable, Sequence

import numpy as np
import torch

from consensus_cli.data.dataset import DemoDataset, Episode
from consensus_cli.data.keys import ACTION_LAYOUT, ROBOT_STATE_KEY, ROBOT_STATE_LAYOUT
from consensus_cli.data.sampler import WindowSampler
from consensus_cli.diffusion import SamplerConfig
from consensus_cli.errors import ConsensusError
from consensus_cli.policy.composed import load_policy
from consensus_cli.sim.robot import matrices_from_rot6d


def offline_action_error(policy_path: str | os.PathLike, data: str | os.PathLike, *, split: str = "valid",
                         windows: int = 64, seed: int = 0, sampler: SamplerConfig | None = None,
                         batch_size: int = 64, decisions: bool = True, device="cpu",
                         name: Callable[[str], str] = str) -> dict:
    """``device``: where the policy samples (auto, cpu, cuda[:N], mps); its sampler noise is drawn there. An
    error names a parameter as ``name(key)`` does (the CLI passes its flags' spelling)."""
    from consensus_cli.devices import resolve_device

    for key, value in (("windows", windows), ("batch_size", batch_size)):
        if value < 1:
            raise ConsensusError(f"{name(key)} must be >= 1, got {value}")
    policy = load_policy(policy_path, device=resolve_device(device))
    if sampler is not None:
        policy.sampler = sampler
    with DemoDataset(data) as ds:
        names = ds.split(split)
        if not names:
            raise ConsensusError(f"dataset '{data}' has no episodes in split '{split}': use {name('split')} train or valid")
        missing = [k for k in policy.obs_keys if k not in ds.obs_shapes]
        if missing:
            raise ConsensusError(f"dataset '{data}' lacks observations {missing} that the policy reads")
        eps = [ds.read_episode(n, policy.obs_keys) for n in names]
    n_obs, n_act = policy.n_obs_steps, policy.n_action_steps
    ws = WindowSampler(eps, policy.obs_keys, policy.horizon, n_obs, n_act)
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(ws), size=min(windows, len(ws)), replace=False))
    gen = torch.Generator(device=policy.device).manual_seed(seed)  # the sampler draws on the policy's device
    pos_err, grip_err, hold_err, rot_err = [], [], [], []
    p0, p1 = ACTION_LAYOUT["ee_pos"]
    g0, g1 = ACTION_LAYOUT["gripper"]
    r0, r1 = ACTION_LAYOUT["ee_rot6d"]
    sl = slice(n_obs - 1, n_obs - 1 + n_act)  # the actions executed from the current step on
    for start in range(0, len(idx), batch_size):
        b = ws.batch(idx[start:start + batch_size])
        pred = policy.predict_chunk(b["obs"], generator=gen).actions
        gt = b["action"]
        pos_err.append(np.linalg.norm(pred[:, sl, p0:p1] - gt[:, sl, p0:p1], axis=-1).ravel())
        grip_err.append(np.abs(pred[:, sl, g0:g1] - gt[:, sl, g0:g1]).ravel())
        hold_err.append(np.linalg.norm(gt[:, n_obs - 1:n_obs, p0:p1] - gt[:, sl, p0:p1], axis=-1).ravel())
        rot_err.append(rotation_error_deg(pred[:, sl, r0:r1], gt[:, sl, r0:r1]).ravel())
    pe, ge, he, re = (np.concatenate(x) for x in (pos_err, grip_err, hold_err, rot_err))
    extra = {"orientation_error_deg": _nanmean(re)}
    if decisions:
        predict = lambda obs: policy.predict_chunk(obs, generator=gen).actions
        extra["grasp_decisions"] = grasp_decisions(predict, ws, eps, n_act, batch_size=batch_size)
    extra["first_chunk"] = first_chunk_orientation(policy, ws, eps, gen, batch_size=batch_size)  # after: same draws as before
    return {"policy": str(policy_path), "data": str(data), "split": split, "windows": int(len(idx)), "seed": seed,
            "sampler": asdict(policy.sampler), "n_action_steps": n_act,
            "position_error_m": {"mean": float(pe.mean()), "median": float(np.median(pe)), "p90": float(np.quantile(pe, 0.9))},
            "gripper_error": float(ge.mean()), "hold_baseline_m": float(he.mean()), **extra}


def rotation_error_deg(pred6: np.ndarray, gt6: np.ndarray) -> np.ndarray:
    """Geodesic angle in degrees between two (..., 6) rot6d arrays; NaN where either is degenerate."""
    Ra, Rb = matrices_from_rot6d(pred6), matrices_from_rot6d(gt6)
    cos = (np.einsum("...ij,...ij->...", Ra, Rb) - 1.0) / 2.0  # trace(Ra^T Rb) = 1 + 2 cos(angle)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _nanmean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


def first_windows(ws: WindowSampler, episodes: Sequence[Episode]) -> np.ndarray:
    """Index of each episode's first window (current frame 0) in ``ws``, which samples ``episodes`` in
    order with one window per frame (WindowSampler's default padding); frame t of episode e is first[e] + t."""
    if len(ws) != sum(len(ep) for ep in episodes):
        raise RuntimeError("this score needs one window per frame (WindowSampler's default padding)")
    return np.concatenate([[0], np.cumsum([len(ep) for ep in episodes])[:-1]])


def first_chunk_orientation(policy, ws: WindowSampler, episodes: Sequence[Episode], gen: torch.Generator,
                            batch_size: int = 64) -> dict:
    """Orientation error of the executed actions on each episode's first window, and the same error for
    holding the orientation the episode starts in (robot state), which a policy that copies its state scores."""
    idx = first_windows(ws, episodes)
    r0, r1 = ACTION_LAYOUT["ee_rot6d"]
    s0, s1 = ROBOT_STATE_LAYOUT["ee_rot6d"]
    sl = slice(ws.n_obs_steps - 1, ws.n_obs_steps - 1 + policy.n_action_steps)
    err, hold = [], []
    for start in range(0, len(idx), batch_size):
        b = ws.batch(idx[start:start + batch_size])
        gt = b["action"][:, sl, r0:r1]
        err.append(rotation_error_deg(policy.predict_chunk(b["obs"], generator=gen).actions[:, sl, r0:r1], gt).mean(1))
        if ROBOT_STATE_KEY in b["obs"]:
            now = b["obs"][ROBOT_STATE_KEY][:, -1:, s0:s1]
            hold.append(rotation_error_deg(np.broadcast_to(now, gt.shape), gt).mean(1))
    return {"episodes": int(len(idx)), "orientation_error_deg": _nanmean(np.concatenate(err)),
            "hold_start_orientation_deg": _nanmean(np.concatenate(hold)) if hold else None}


def closed_runs(actions: np.ndarray, threshold: float = 0.5, still_m: float = 1e-4) -> list[tuple[int, int, int, str]]:
    """Maximal runs of a closed gripper command in an (T, A) action array, as (start, decision, end, kind).

    ``end`` is exclusive. ``kind`` is "held" when the run lasts to the episode's last step, else "released".
    ``decision`` is where the demonstration acts on what it felt. That is the first step of the run whose
    commanded position moves by more than ``still_m`` (e.g. the lift), or the release, whichever comes first."""
    p0, p1 = ACTION_LAYOUT["ee_pos"]
    g = actions[:, ACTION_LAYOUT["gripper"][0]]
    closed = np.concatenate([[False], g > threshold, [False]])
    edges = np.flatnonzero(np.diff(closed.astype(np.int8)))
    T = len(g)
    moved = np.concatenate([[False], np.linalg.norm(np.diff(actions[:, p0:p1], axis=0), axis=1) > still_m])
    runs = []
    for a, b in zip(edges[::2], edges[1::2]):
        m = np.flatnonzero(moved[a + 1:b])
        d = int(a + 1 + m[0]) if m.size else int(b)
        runs.append((int(a), d, int(b), "held" if b == T else "released"))
    return runs


def grasp_decisions(predict: Callable[[dict], np.ndarray], ws: WindowSampler, episodes: Sequence[Episode],
                    n_act: int, batch_size: int = 64) -> dict:
    """Predicted vs demonstrated open fraction on the windows around each closed run's decision and end.

    ``ws`` samples ``episodes`` (in that order); ``predict`` maps a batch of observation histories to action
    chunks (B, horizon, A); ``n_act`` actions from the current step count as executed."""
    g0 = ACTION_LAYOUT["gripper"][0]
    n_obs = ws.n_obs_steps
    first = first_windows(ws, episodes)
    idx, kinds, runs = [], [], {"held": 0, "released": 0}
    for e, ep in enumerate(episodes):
        for a, d, b, kind in closed_runs(ep.actions):
            runs[kind] += 1
            for t in range(max(a, d - n_act), b):  # from the first plan that reaches the decision to the run's end
                idx.append(first[e] + t)
                kinds.append(kind)
    out = {k: {"runs": runs[k], "windows": 0, "predicted_open": None, "demonstrated_open": None} for k in runs}
    if not idx:
        return out
    idx, kinds = np.asarray(idx), np.asarray(kinds)
    sl = slice(n_obs - 1, n_obs - 1 + n_act)
    pred_open, demo_open = [], []
    for start in range(0, len(idx), batch_size):
        b = ws.batch(idx[start:start + batch_size])
        pred = np.asarray(predict(b["obs"]))
        pred_open.append((pred[:, sl, g0] <= 0.5).mean(1))
        demo_open.append((b["action"][:, sl, g0] <= 0.5).mean(1))
    po, do = np.concatenate(pred_open), np.concatenate(demo_open)
    for k in out:
        m = kinds == k
        if m.any():
            out[k].update(windows=int(m.sum()), predicted_open=float(po[m].mean()), demonstrated_open=float(do[m].mean()))
    return out
