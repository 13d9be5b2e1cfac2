"""Perturbation importance of each modality along rollouts (the paper's analysis).

At step t, for modality m: add N(0, sigma^2) to m's normalized input, recompute the action chunk with the
same sampler noise, and measure the normalized L2 distance to the unperturbed chunk

    I_m(t) = mean_draws  || a_pert - a || / sqrt(H * A)        (in the normalized action space, i.e. RMS)

smoothed over time with an EMA:  S_m(t) = alpha I_m(t) + (1 - alpha) S_m(t - 1),  alpha = 0.1.
The router's consensus weights at each step are recorded beside it, and the first fingertip contact marked.
"""

from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from consensus_cli.data.keys import ROBOT_STATE_KEY
from consensus_cli.errors import ConsensusError
from consensus_cli.fileio import atomic_path, write_json_atomic, write_text_atomic
from consensus_cli.policy.composed import ComposedPolicy, load_policy
from consensus_cli.policy.modalities import modality_of_key


@dataclass
class ImportanceConfig:
    noise_sigma: float = 0.1
    episodes: int = 5
    seed: int = 5000
    draws: int = 2
    ema_alpha: float = 0.1
    stride: int = 1  # evaluate every `stride` control steps
    max_steps: int = 0  # 0: whole episodes; else stop each episode after this many control steps

    def check(self) -> None:
        if not self.noise_sigma > 0:
            raise ConsensusError(f"--noise-sigma must be > 0, got {self.noise_sigma}")
        if not 0 < self.ema_alpha <= 1:
            raise ConsensusError(f"--ema-alpha must be in (0, 1], got {self.ema_alpha}")
        if self.episodes < 1 or self.draws < 1 or self.stride < 1:
            raise ConsensusError("--episodes, --draws and --stride must be >= 1")
        if self.max_steps < 0:
            raise ConsensusError(f"--max-steps must be >= 0 (0: whole episodes), got {self.max_steps}")


def perturbed_modalities(policy: ComposedPolicy) -> list[str]:
    """The modalities whose inputs the policy reads (robot state joins every expert and is not one)."""
    return sorted({modality_of_key(k) for k in policy.obs_keys if k != ROBOT_STATE_KEY and modality_of_key(k)})


def chunk_importance(policy: ComposedPolicy, history: dict[str, np.ndarray], modality: str, sigma: float,
                     draws: int, noise_seed: int, pert_gen: torch.Generator, base=None) -> tuple[float, object]:
    """I_m for one observation history; returns (importance, the unperturbed ChunkResult)."""
    gen = lambda: torch.Generator().manual_seed(noise_seed)  # the same sampler noise for every chunk
    base = base or policy.predict_chunk(history, generator=gen())
    a = policy.action_normalizer.normalize(torch.from_numpy(base.actions))
    dists = []
    for _ in range(draws):
        def transform(key, x):
            if modality_of_key(key) != modality:
                return x
            return x + sigma * torch.randn(x.shape, generator=pert_gen, dtype=x.dtype)
        pert = policy.predict_chunk(history, generator=gen(), transform=transform)
        ap = policy.action_normalizer.normalize(torch.from_numpy(pert.actions))
        dists.append(float((ap - a).norm() / np.sqrt(a.numel())))
    return float(np.mean(dists)), base


def run_importance(policy_path: str | os.PathLike, *, task: str | None = None, cfg: ImportanceConfig | None = None,
                   out_dir: str | os.PathLike = "imp", progress=None) -> dict:
    """Roll the policy out and record per-step, per-modality importance; writes CSV, PNG and JSON."""
    from consensus_cli.evaluation.rollout import check_seed_overlap
    from consensus_cli.sim import canonical_task, make_env

    cfg = cfg or ImportanceConfig()
    cfg.check()
    policy = load_policy(policy_path)
    task = canonical_task(task or policy.task or "")
    check_seed_overlap(range(cfg.seed, cfg.seed + cfg.episodes), policy.train_seeds)
    mods = perturbed_modalities(policy)
    if not mods:
        raise ConsensusError(f"policy '{policy_path}' reads no modality besides robot state: nothing to perturb")
    env = make_env(task)
    pert_gen = torch.Generator().manual_seed(cfg.seed)
    rows: list[dict] = []
    n_obs = policy.n_obs_steps
    for ep in range(cfg.episodes):
        seed = cfg.seed + ep
        obs, info = env.reset(seed=seed)
        policy.reset(seed=seed)
        hist: list[dict] = []
        ema = {m: None for m in mods}
        t, done = 0, False
        while not done and (cfg.max_steps == 0 or t < cfg.max_steps):
            o = {k: obs[k] for k in policy.obs_keys if k in obs}
            hist = (hist or [o] * (n_obs - 1))[-(n_obs - 1):] + [o] if n_obs > 1 else [o]
            if t % cfg.stride == 0:
                history = {k: np.stack([h[k] for h in hist]) for k in o}
                base = None
                row = {"episode": ep, "seed": seed, "step": t, "sim_time_s": float(info.get("sim_time_s", 0.0)),
                       "in_contact": bool(info.get("in_contact", False))}
                for m in mods:
                    imp, base = chunk_importance(policy, history, m, cfg.noise_sigma, cfg.draws, seed * 1000 + t,
                                                 pert_gen, base)
                    ema[m] = imp if ema[m] is None else cfg.ema_alpha * imp + (1 - cfg.ema_alpha) * ema[m]
                    row[f"importance_{m}"] = imp
                    row[f"ema_{m}"] = ema[m]
                for name, w in zip(policy.modalities, base.weights[0]):
                    row[f"weight_{name}"] = float(w)
                rows.append(row)
            action = policy.act(o)
            obs, _, term, trunc, info = env.step(action)
            done = term or trunc
            t += 1
        if progress:
            progress(ep, bool(info.get("success", False)))
    env.close()
    summary = summarize(rows, mods, policy.modalities)
    summary.update({"policy": str(policy_path), "task": task, "config": cfg.__dict__, "modalities": mods})
    out_dir = Path(out_dir)
    write_csv(out_dir / "importance.csv", rows)
    write_json_atomic(out_dir / "importance.json", summary)
    plot_importance(out_dir / "importance.png", rows, mods, policy.modalities, cfg)
    return summary


def summarize(rows: list[dict], mods: list[str], weight_names: list[str]) -> dict:
    """Mean raw importance per modality before the first contact of each episode and after it."""
    pre = {m: [] for m in mods}
    post = {m: [] for m in mods}
    w_pre = {n: [] for n in weight_names}
    w_post = {n: [] for n in weight_names}
    for ep in sorted({r["episode"] for r in rows}):
        ep_rows = [r for r in rows if r["episode"] == ep]
        onset = next((r["step"] for r in ep_rows if r["in_contact"]), None)
        for r in ep_rows:
            after = onset is not None and r["step"] >= onset
            for m in mods:
                (post if after else pre)[m].append(r[f"importance_{m}"])
            for n in weight_names:
                (w_post if after else w_pre)[n].append(r[f"weight_{n}"])
    mean = lambda d: {k: (float(np.mean(v)) if v else None) for k, v in d.items()}
    onsets = []
    for ep in sorted({r["episode"] for r in rows}):
        onsets.append(next((r["step"] for r in rows if r["episode"] == ep and r["in_contact"]), None))
    return {"pre_contact": mean(pre), "post_contact": mean(post), "weights_pre_contact": mean(w_pre),
            "weights_post_contact": mean(w_post), "contact_onset_steps": onsets, "n_rows": len(rows)}


def write_csv(path: Path, rows: list[dict]) -> None:
    if not rows:
        raise ConsensusError("no importance rows were recorded (episodes ended at once?)")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0].keys()))
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(path, buf.getvalue())


def plot_importance(path: Path, rows: list[dict], mods: list[str], weight_names: list[str], cfg: ImportanceConfig) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes = sorted({r["episode"] for r in rows})
    fig, axes = plt.subplots(len(episodes), 1, figsize=(8, 2.4 * len(episodes)), squeeze=False, sharex=True)
    for ax, ep in zip(axes[:, 0], episodes):
        er = [r for r in rows if r["episode"] == ep]
        ts = [r["sim_time_s"] for r in er]
        for m in mods:
            ax.plot(ts, [r[f"ema_{m}"] for r in er], label=f"importance {m} (EMA {cfg.ema_alpha})", lw=2)
        onset = next((r["sim_time_s"] for r in er if r["in_contact"]), None)
        if onset is not None:
            ax.axvline(onset, color="k", ls="--", lw=1, label="first contact")
        ax.set_ylabel("importance")
        ax.set_title(f"episode seed {er[0]['seed']}", fontsize=9)
        if len(weight_names) > 1:
            ax2 = ax.twinx()
            for n in weight_names:
                ax2.plot(ts, [r[f"weight_{n}"] for r in er], ls=":", lw=1.5, label=f"weight {n}")
            ax2.set_ylim(0, 1)
            ax2.set_ylabel("consensus weight")
            if ep == episodes[0]:
                ax2.legend(loc="upper right", fontsize=7)
        if ep == episodes[0]:
            ax.legend(loc="upper left", fontsize=7)
    axes[-1, 0].set_xlabel("simulated time (s)")
    fig.suptitle(f"perturbation importance, sigma = {cfg.noise_sigma}")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)
