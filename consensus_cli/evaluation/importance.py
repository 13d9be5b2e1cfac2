"""Perturbation importance of each modality along rollouts (the paper's analysis).

At step t, for modality m: add N(0, sigma^2) to m's normalized input, recompute the action chunk with the
same sampler noise, and measure the normalized L2 distance to the unperturbed chunk

    I_m(t) = mean_draws  || a_pert - a || / sqrt(H * A)        (in the normalized action space, i.e. RMS)

smoothed over time with an EMA:  S_m(t) = alpha I_m(t) + (1 - alpha) S_m(t - 1),  alpha = 0.1.
The router's consensus weights at each step are recorded beside it, and the first fingertip contact marked.

One step's chunks go in one batched ``predict_chunk`` call: the unperturbed chunk and every (modality, draw)
perturbation as rows of one batch, each row with its own generator seeded alike (the same sampler noise).
With the silence gate, which reads the perturbed inputs back, the unperturbed chunk and each modality's
draws get calls of their own, so no row's gate sees another row's round trip through the normalizer.
The perturbation noise of an episode comes from its own generator (seeded with the episode's seed), so
an episode's rows do not depend on the episodes run before it or beside it.

``workers > 1`` runs that many envs in lockstep (:mod:`consensus_cli.evaluation.lockstep`): the workers
step the simulators in parallel, the actions' chunks are sampled in batched calls, and every episode's rows
equal those of ``workers=1`` bit for bit.
"""

from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from consensus_cli.data.keys import ROBOT_STATE_KEY
from consensus_cli.errors import ConsensusError
from consensus_cli.fileio import png_figure, write_json_atomic, write_text_atomic
from consensus_cli.policy.composed import ComposedPolicy, load_policy
from consensus_cli.policy.modalities import modality_of_key
from consensus_cli.schema import check_number


MAX_EPISODES = 100_000  # episodes of one run: an analysis here, and a recipe's collect / evaluate / robustness
MAX_SEED = 2 ** 31 - 1  # env seeds: an episode's configuration (a training's seed is TrainConfig's)
MAX_DRAWS = 64  # noise draws per modality and step: each adds a row to the policy's batch


@dataclass
class ImportanceConfig:
    noise_sigma: float = 0.1
    episodes: int = 5
    seed: int = 5000
    draws: int = 2
    ema_alpha: float = 0.1
    stride: int = 1  # evaluate every `stride` control steps
    max_steps: int = 0  # 0: whole episodes; else stop each episode after this many control steps

    def check(self, name: Callable[[str], str] = str) -> None:
        """Each field in its range; errors spell the field as ``name`` does (the CLI: its flag)."""
        check_number(self.noise_sigma, name("noise_sigma"), low=0, low_open=True)
        check_number(self.ema_alpha, name("ema_alpha"), low=0, high=1, low_open=True)
        check_number(self.episodes, name("episodes"), low=1, high=MAX_EPISODES, integer=True)
        check_number(self.seed, name("seed"), low=0, high=MAX_SEED, integer=True)
        check_number(self.draws, name("draws"), low=1, high=MAX_DRAWS, integer=True)
        check_number(self.stride, name("stride"), low=1, high=1_000_000, integer=True)
        check_number(self.max_steps, name("max_steps"), low=0, high=10_000_000, integer=True, hint="0: whole episodes")


def perturbed_modalities(policy: ComposedPolicy) -> list[str]:
    """The modalities whose inputs the policy reads (robot state joins every expert and is not one)."""
    return sorted({modality_of_key(k) for k in policy.obs_keys if k != ROBOT_STATE_KEY and modality_of_key(k)})


def chunk_importance(policy: ComposedPolicy, history: dict[str, np.ndarray], modalities: Sequence[str], sigma: float,
                     draws: int, noise_seed: int, pert_gen: torch.Generator,
                     faulty: np.ndarray | None = None) -> tuple[dict[str, float], np.ndarray]:
    """I_m for one observation history {key: (n_obs, ...)}, every modality in `modalities`; returns
    ({modality: importance}, the unperturbed chunk's consensus weights per expert). ``faulty`` ((N,) bool, the
    health check's): those experts are dropped from every row, as the rollout drops them."""
    owners: list[str | None] = [None] + [m for m in modalities for _ in range(draws)]  # row r perturbs owners[r]
    if policy.gate is None:
        calls = [list(range(len(owners)))]
    else:
        calls = [[0]] + [[r for r, o in enumerate(owners) if o == m] for m in modalities]
    actions: dict[int, Tensor] = {}
    weights = None
    for rows in calls:
        mine = [owners[r] for r in rows]

        def transform(key: str, x: Tensor, mine=mine) -> Tensor:
            hit = [b for b, m in enumerate(mine) if m is not None and m == modality_of_key(key)]
            if not hit:
                return x
            x = x.clone()
            for b in hit:  # row by row from the episode's (CPU) generator: the same draws in any batch, on any device
                x[b] = x[b] + sigma * torch.randn(x.shape[1:], generator=pert_gen, dtype=x.dtype).to(x.device)
            return x

        batch = {k: np.repeat(v[None], len(rows), axis=0) for k, v in history.items()}
        gens = [torch.Generator(device=policy.device).manual_seed(noise_seed) for _ in rows]  # the sampler's, on its device
        faults = None if faulty is None else np.repeat(np.asarray(faulty, bool)[None], len(rows), axis=0)
        res = policy.predict_chunk(batch, generator=gens, transform=transform, faults=faults)
        a = policy.action_normalizer.normalize(torch.from_numpy(res.actions).to(policy.device)).cpu()
        for b, r in enumerate(rows):
            actions[r] = a[b]
        if rows[0] == 0:
            weights = res.weights[0]
    base = actions[0]
    imp = {}
    for m in modalities:
        d = [float((actions[r] - base).norm() / np.sqrt(base.numel())) for r, o in enumerate(owners) if o == m]
        imp[m] = float(np.mean(d))
    return imp, weights


@dataclass
class _Episode:
    index: int
    seed: int
    state: object
    pert_gen: torch.Generator
    obs: dict
    info: dict
    hist: list = field(default_factory=list)
    ema: dict = field(default_factory=dict)
    t: int = 0
    evals: int = 0  # importance evaluations so far (per-chunk progress)


def run_importance(policy_path: str | os.PathLike, *, task: str | None = None, cfg: ImportanceConfig | None = None,
                   out_dir: str | os.PathLike = "imp", progress=None, workers: int = 1, device="cpu",
                   shard=None, health=None, chunk_progress=None, name: Callable[[str], str] = str) -> dict:
    """Roll the policy out and record per-step, per-modality importance; writes CSV, PNG and JSON.

    ``workers > 1``: that many envs in lockstep worker processes (the same rows as ``workers=1``); the envs
    stay on the CPU, the policy runs on ``device`` (auto, cpu, cuda[:N], mps) in this process. ``shard``
    (:class:`~consensus_cli.evaluation.shards.Shard`): only that block of the episodes, the summary carrying
    a ``shard`` record; ``consensus merge`` joins the shards' folders into the unsharded one. ``health``
    (:class:`~consensus_cli.policy.health.HealthCheck`): the rollout's sensor health check; the experts it
    finds faulty are dropped from the actions' chunks and from the importance rows alike, and the summary
    lists the fault events. ``chunk_progress(advance=0, total=None)``: called first with ``total`` (the
    episodes x the most importance evaluations one can have), then once per evaluation (one batched chunk
    call), and with an episode's unused rest when it ends. An error names a parameter or ``cfg`` field as
    ``name(key)`` does (the CLI passes its flags' spelling)."""
    from consensus_cli.evaluation.lockstep import EnvWorkers, LocalEnvs, act_padded, policy_threads
    from consensus_cli.evaluation.episode import fault_events
    from consensus_cli.evaluation.rollout import check_policy_keys, check_seed_overlap
    from consensus_cli.sim import canonical_task

    cfg = cfg or ImportanceConfig()
    cfg.check(name=name)
    if workers < 1:
        raise ConsensusError(f"{name('workers')} must be >= 1, got {workers}")
    from consensus_cli.evaluation.shards import eval_device

    dev = eval_device(device)
    lo, hi = (0, cfg.episodes) if shard is None else shard.block(cfg.episodes)
    if hi <= lo:
        raise ConsensusError(f"{name('shard')} {shard}: {cfg.episodes} episodes leave shard {shard.index} none; "
                             f"use at most {cfg.episodes} shards")
    policy = load_policy(policy_path, device=dev)
    policy.health = health
    task = canonical_task(task or policy.task or "")
    check_seed_overlap(range(cfg.seed, cfg.seed + cfg.episodes), policy.train_seeds, name=name)
    mods = perturbed_modalities(policy)
    if not mods:
        raise ConsensusError(f"policy '{policy_path}' reads no modality besides robot state: nothing to perturb")
    from consensus_cli.procs import cap_workers

    n = cap_workers(workers, hi - lo, flag=name("workers"), per_cpu=2)  # lockstep envs, as rollout's
    pending = list(range(lo, hi))
    rows: list[dict] = []
    n_obs = policy.n_obs_steps
    from consensus_cli.sim import task_configs

    task_cfg, sim_cfg = task_configs(task)
    cap = int(round(task_cfg.time_limit_s / sim_cfg.control_dt_s))
    cap = min(cap, cfg.max_steps) if cfg.max_steps else cap
    units = max(1, -(-cap // cfg.stride))  # importance evaluations an episode can have
    if chunk_progress is not None:
        chunk_progress(total=units * (hi - lo))
    faults: dict[int, list] = {}
    Envs = LocalEnvs if n == 1 else EnvWorkers
    with policy_threads(policy), Envs(n, task, {}, (), policy.obs_keys) as envs:
        slots: list[_Episode | None] = [None] * n

        def start(i: int) -> None:
            if not pending:
                slots[i] = None
                return
            ep = pending.pop(0)
            seed = cfg.seed + ep
            envs.send(i, "reset", seed)
            slots[i] = _Episode(ep, seed, policy.new_episode(seed), torch.Generator().manual_seed(seed), {}, {},
                                ema={m: None for m in mods})

        def started(i: int) -> None:
            if slots[i] is not None:
                r = envs.recv(i)
                check_policy_keys(policy.obs_keys, r["obs_keys"])
                slots[i].obs, slots[i].info = r["obs"], r["info"]

        for i in range(n):
            start(i)
        for i in range(n):
            started(i)
        while any(s is not None for s in slots):
            live = [i for i, s in enumerate(slots) if s is not None]
            # the actions first: with the health check the monitors then have seen this step's observation,
            # and the rows drop what the chunks drop (the rows' draws do not depend on the actions' sampling)
            actions = act_padded(policy, [slots[i].state for i in live], [slots[i].obs for i in live])
            for i in live:
                e = slots[i]
                o = e.obs
                e.hist = (e.hist or [o] * (n_obs - 1))[-(n_obs - 1):] + [o] if n_obs > 1 else [o]
                if e.t % cfg.stride == 0:
                    history = {k: np.stack([h[k] for h in e.hist]) for k in o}
                    row = {"episode": e.index, "seed": e.seed, "step": e.t,
                           "sim_time_s": float(e.info.get("sim_time_s", 0.0)),
                           "in_contact": bool(e.info.get("in_contact", False))}
                    monitor = getattr(e.state, "health", None)
                    imps, weights = chunk_importance(policy, history, mods, cfg.noise_sigma, cfg.draws,
                                                     e.seed * 1000 + e.t, e.pert_gen,
                                                     None if monitor is None else monitor.faulty())
                    if chunk_progress is not None and e.evals < units:
                        e.evals += 1
                        chunk_progress(advance=1)
                    for m in mods:
                        imp = imps[m]
                        e.ema[m] = imp if e.ema[m] is None else cfg.ema_alpha * imp + (1 - cfg.ema_alpha) * e.ema[m]
                        row[f"importance_{m}"] = imp
                        row[f"ema_{m}"] = e.ema[m]
                    for name, w in zip(policy.modalities, weights):
                        row[f"weight_{name}"] = float(w)
                    rows.append(row)
            for i, a in zip(live, actions):
                envs.send(i, "step", a)
            ended = []
            for i in live:
                r = envs.recv(i)
                e = slots[i]
                e.t += 1
                e.info = r["info"]
                if r["done"] or (cfg.max_steps and e.t >= cfg.max_steps):
                    if progress:
                        progress(e.index, bool(e.info.get("success", False)))
                    if chunk_progress is not None:
                        chunk_progress(advance=units - e.evals)
                    if health is not None:
                        faults[e.index] = fault_events(e.state)
                    ended.append(i)
                else:
                    e.obs = r["obs"]
            for i in ended:
                start(i)
            for i in ended:
                started(i)
    record = None
    if shard is not None:
        from consensus_cli.evaluation.shards import shard_record

        record = shard_record(shard, cfg.seed, cfg.episodes, policy_path, dev)
    return write_importance(out_dir, rows, mods, list(policy.modalities), policy=str(policy_path), task=task,
                            cfg=cfg, shard=record, faults=None if health is None else faults)


def write_importance(out_dir: str | os.PathLike, rows: list[dict], mods: list[str], weight_names: list[str], *,
                     policy: str, task: str, cfg: ImportanceConfig, shard: dict | None = None,
                     faults: dict[int, list] | None = None) -> dict:
    """importance.csv, .json and .png of these rows into `out_dir` (a run's and `merge`'s writer); the summary.
    ``faults`` ({episode: fault events}, with the health check) goes into the summary as "sensor_faults"."""
    rows = sorted(rows, key=lambda r: (r["episode"], r["step"]))
    summary = summarize(rows, mods, weight_names)
    summary.update({"policy": str(policy), "task": task, "config": dict(cfg.__dict__), "modalities": list(mods)})
    if faults is not None:
        from consensus_cli.policy.health import summarize_faults

        summary["sensor_faults"] = {**(summarize_faults([faults[k] for k in sorted(faults)]) or {}),
                                    "per_episode": {str(k): faults[k] for k in sorted(faults)}}
    if shard is not None:
        summary["shard"] = shard
    out_dir = Path(out_dir)
    write_csv(out_dir / "importance.csv", rows)
    write_json_atomic(out_dir / "importance.json", summary)
    plot_importance(out_dir / "importance.png", rows, mods, weight_names, cfg)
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
    episodes = sorted({r["episode"] for r in rows})
    with png_figure(path, len(episodes), 1, figsize=(8, 2.4 * len(episodes)), squeeze=False, sharex=True,
                    save_dpi=90) as (fig, axes):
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


# --- merging shards (`consensus merge` of importance folders) -------------------------------------
_INT_COLUMNS = ("episode", "seed", "step")
_BOOL_COLUMNS = ("in_contact",)


def read_importance_rows(path: Path) -> tuple[list[str], list[dict]]:
    """(columns, rows) of an importance.csv with the types the run wrote (ints, bools, floats)."""
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            cols = list(reader.fieldnames or [])
            rows = []
            for r in reader:
                rows.append({k: (int(v) if k in _INT_COLUMNS else (v == "True") if k in _BOOL_COLUMNS else float(v))
                             for k, v in r.items()})
    except FileNotFoundError:
        raise ConsensusError(f"merge: {path} does not exist: an importance shard is the folder that "
                             "`consensus importance --shard I/N --out` wrote, with importance.csv and importance.json") from None
    except (ValueError, TypeError, OSError) as e:
        raise ConsensusError(f"merge: {path} cannot be read as importance rows ({e})") from None
    return cols, rows


def merge_importance(dirs: Sequence[str | os.PathLike], out_dir: str | os.PathLike) -> dict:
    """Write the unsharded importance folder (csv, json, png) from its shards' folders; returns the summary."""
    from consensus_cli.evaluation.shards import block_of, check_shards, device_type, shard_of
    from consensus_cli.fileio import read_json

    records = []
    for d in dirs:
        d = Path(d)
        summary = read_json(d / "importance.json", "importance shard summary")
        s = shard_of(summary, str(d), "importance")
        cols, rows = read_importance_rows(d / "importance.csv")
        summary["_key"] = {"count": s["count"], "seed list": s["all_seeds"], "policy": s.get("policy_sha256"),
                           "task": summary.get("task"), "config": summary.get("config"),
                           "modalities": summary.get("modalities"), "columns": cols,
                           "device type": device_type(s.get("device", "cpu"))}
        summary["_rows"] = rows
        records.append((str(d), summary))
    fields = ("policy", "task", "config", "modalities", "columns", "seed list", "count", "device type")
    ordered = check_shards(records, fields, "importance")
    rows: list[dict] = []
    for name, summary in ordered:
        s = summary["shard"]
        lo, hi = block_of(s)
        got = sorted({r["episode"] for r in summary["_rows"]})
        if got != list(range(lo, hi)):
            raise ConsensusError(f"merge: {name} holds episodes {got}, not its block {lo}..{hi - 1} of shard "
                                 f"{s['index']}/{s['count']}: the folder was edited or cut")
        rows += summary["_rows"]
    first = ordered[0][1]
    cols = first["_key"]["columns"]
    weight_names = [c[len("weight_"):] for c in cols if c.startswith("weight_")]
    cfg = ImportanceConfig(**first["config"])
    return write_importance(out_dir, rows, list(first["modalities"]), weight_names, policy=first["policy"],
                            task=first["task"], cfg=cfg)
