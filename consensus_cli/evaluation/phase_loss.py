"""Noise-prediction loss by phase: what a router that minimizes the composed loss sees.

A learned router is fitted by minimizing the composed noise-prediction loss, MSE(sum_ij w_ij eps_ij, eps), on
demonstration windows. This analysis scores windows of a dataset split, separately before each episode's
first touch (no tactile reading above ``contact_threshold`` at the window's current step) and from it on, the
phases of the importance analysis. For each phase it gives each expert's own loss (also by action part:
position, rotation, gripper), the composed loss at the policy's weights and at equal weights, and the
policy's mean weight per expert. With two experts it also
gives the constant weight on the first one that minimizes the composed loss in that phase (closed form):
the weight a router that fitted that phase perfectly, and that phase alone, would learn.

If that loss-optimal weight already favours the expert whose modality the task does not need in a phase,
the router's weights come from its objective, not from a poor fit: a better-fitted router would follow
the loss further. The composition is scored as fitted, without the silence gate or a prior.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from consensus_cli.data.dataset import DemoDataset
from consensus_cli.data.keys import ACTION_LAYOUT, key_kind
from consensus_cli.data.sampler import WindowSampler
from consensus_cli.errors import ConsensusError
from consensus_cli.policy.composed import load_policy
from consensus_cli.policy.expert import ModalityExpert, to_tensors

PHASES = ("pre_contact", "post_contact")


def contact_onsets(episodes, contact_threshold: float) -> list[int | None]:
    """Each episode's first step with a tactile reading above the threshold (None: never touched)."""
    onsets = []
    for ep in episodes:
        pads = [np.abs(v).reshape(len(v), -1).max(-1) for k, v in ep.obs.items() if key_kind(k) == "tactile"]
        if not pads:
            raise ConsensusError("the dataset has no tactile observations: the phases are defined by first touch")
        touched = np.flatnonzero(np.max(pads, axis=0) > contact_threshold)
        onsets.append(int(touched[0]) if touched.size else None)
    return onsets


@torch.no_grad()
def phase_losses(policy_path: str | os.PathLike, data: str | os.PathLike, *, split: str = "valid", draws: int = 4,
                 seed: int = 0, batch_size: int = 64, contact_threshold: float = 1e-6) -> dict:
    """The per-phase losses and weights described above, on every window of ``split`` (``draws`` noise draws
    per window, seeded)."""
    if draws < 1 or batch_size < 1:
        raise ConsensusError(f"draws and batch_size must be >= 1, got {draws} and {batch_size}")
    policy = load_policy(policy_path)
    experts, names = policy.experts, list(policy.modalities)
    if len(experts) < 2:
        raise ConsensusError(f"'{policy_path}' composes one expert: the analysis compares the experts of a composition")
    with DemoDataset(data) as ds:
        tactile = [k for k in ds.obs_keys if key_kind(k) == "tactile"]
        episodes = ds.read_episodes(split, sorted(set(policy.obs_keys) | set(tactile)))
    onsets = contact_onsets(episodes, contact_threshold)
    ws = WindowSampler(episodes, policy.obs_keys, policy.horizon, policy.n_obs_steps, policy.n_action_steps)
    current = ws.sample_start + policy.n_obs_steps - 1  # the window's current step in its episode
    onset = np.array([np.inf if o is None else o for o in onsets])[ws.sample_episode]
    post = current >= onset

    gen = torch.Generator().manual_seed(seed)
    keep = [True] * len(experts)
    per_rows: dict[str, list] = {"own": [], "composed": [], "equal": [], "weights": [], "cross": [], "gap": [],
                                 **{f"part:{p}": [] for p in ACTION_LAYOUT}}
    for start in range(0, len(ws), batch_size):
        b = ws.batch(np.arange(start, min(start + batch_size, len(ws))))
        tens = to_tensors(b["obs"])
        B = len(b["action"])
        noise, k, a_k = experts[0].schedule.training_draws(
            experts[0].normalize_actions(torch.from_numpy(b["action"])), gen, draws)
        conds = [e.conditions(e.normalize_obs(tens)) for e in experts]
        emb = [ModalityExpert.embedding(c) for c in conds]
        k_router = k[:B] if policy.router is not None and policy.router.per_step else None
        w = policy.subpolicy_weights(emb, keep, k_router, B)  # [(B, K_i)]
        eps_ij = [torch.stack([sp(a_k, k, c.repeat(draws, 1)) for sp, c in zip(e.subpolicies, cs)])
                  for e, cs in zip(experts, conds)]  # [(K_i, draws*B, H, A)]
        eps_i = [x.mean(0) for x in eps_ij]
        def mse(x, part=slice(None)):  # per window, over the horizon and the action numbers in `part`
            return ((x - noise)[..., part] ** 2).mean(dim=(-1, -2)).view(draws, B).mean(0)

        w_rep = [wi.repeat(draws, 1) for wi in w]
        composed = sum((wi.T[:, :, None, None] * x).sum(0) for wi, x in zip(w_rep, eps_ij))
        equal = sum(eps_i) / len(eps_i)
        per_rows["own"].append(torch.stack([mse(x) for x in eps_i], -1))
        for part, (lo, hi) in ACTION_LAYOUT.items():  # the same loss on one part of the action alone
            per_rows[f"part:{part}"].append(torch.stack([mse(x, slice(lo, hi)) for x in eps_i], -1))
        per_rows["composed"].append(mse(composed))
        per_rows["equal"].append(mse(equal))
        per_rows["weights"].append(torch.stack([wi.sum(-1) for wi in w], -1))
        if len(experts) == 2:  # for the loss-optimal weight on expert 0: sums of (eps - e1).(e0 - e1) and |e0 - e1|^2
            d = eps_i[0] - eps_i[1]
            per_rows["cross"].append(((noise - eps_i[1]) * d).sum(dim=(-1, -2)).view(draws, B).sum(0))
            per_rows["gap"].append((d ** 2).sum(dim=(-1, -2)).view(draws, B).sum(0))
    rows = {key: torch.cat(v).numpy() for key, v in per_rows.items() if v}

    phases = {}
    for phase, mask in zip(PHASES, (~post, post)):
        n = int(mask.sum())
        if n == 0:
            phases[phase] = {"windows": 0}
            continue
        own = rows["own"][mask]
        entry = {"windows": n,
                 "loss": {m: float(own[:, i].mean()) for i, m in enumerate(names)},
                 "loss_by_action_part": {part: {m: float(rows[f"part:{part}"][mask, i].mean()) for i, m in enumerate(names)}
                                         for part in ACTION_LAYOUT},
                 "loss_composed": float(rows["composed"][mask].mean()),
                 "loss_equal": float(rows["equal"][mask].mean()),
                 "weights": {m: float(rows["weights"][mask, i].mean()) for i, m in enumerate(names)},
                 "lowest_own_loss_share": {m: float((own.argmin(-1) == i).mean()) for i, m in enumerate(names)}}
        if "cross" in rows:
            gap = float(rows["gap"][mask].sum())
            entry["loss_optimal_weight"] = {names[0]: float(np.clip(rows["cross"][mask].sum() / gap, 0.0, 1.0))
                                            if gap > 0 else None}
        phases[phase] = entry
    return {"policy": str(policy_path), "data": str(data), "split": split, "windows": int(len(ws)),
            "draws": draws, "seed": seed, "contact_threshold": contact_threshold,
            "episodes_touched": int(sum(o is not None for o in onsets)), "episodes": len(onsets), **phases}
