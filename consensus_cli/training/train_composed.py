"""Training with the composed loss (the paper's main mode) and routers on frozen experts.

    L_composed = MSE( sum_ij w_ij(e) eps_ij(a^k, k), eps )
    L_joint    = L_composed + lambda * sum_i sum_j MSE( eps_ij(a^k, k), eps )     (lambda = --expert-loss-weight)

lambda = 0 reproduces the paper's public code; lambda > 0 keeps every expert a valid standalone policy,
so the parts stay re-composable with `compose`.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from rich.console import Console
from torch import nn

from consensus_cli.data.augment import Augmentation
from consensus_cli.data.dataset import DemoDataset
from consensus_cli.data.keys import ROBOT_STATE_KEY
from consensus_cli.diffusion import NoiseSchedule, SamplerConfig
from consensus_cli.errors import ConsensusError
from consensus_cli.networks.encoders import drawing_rows
from consensus_cli.fileio import sha256_file
from consensus_cli.policy.composition import (check_prior, composed_noise, manual_subpolicy_weights,
                                              member_coefficients, prior_coefficient)
from consensus_cli.policy.gate import SilenceGate, gate_options, gate_weights
from consensus_cli.policy.config import ExpertConfig
from consensus_cli.policy.expert import ModalityExpert, to_tensors
from consensus_cli.policy.expert_file import ExpertFile, load_expert, save_expert
from consensus_cli.policy.manifest import check_compatible, write_manifest
from consensus_cli.policy.router import Router, save_router
from consensus_cli.schema import check_number
from consensus_cli.training.train_expert import (load_splits, options_set, select_obs_keys, split_modality_spec,
                                                 training_provenance)
from consensus_cli.training.curves import log_paths
from consensus_cli.training.distributed import is_main_process
from consensus_cli.training.trainer import (Shard, TrainConfig, Trainer, TrainResult, check_finite,
                                            seeded_init, training_draws)


ROUTER_WINDOWS = ("router", "all")  # which training demos a router fits on (fit_router)


def window_rows(batch: dict) -> tuple[int, int, int] | None:
    """This rank's (start, stop, size) of the global batch under data parallelism, else None."""
    shard = batch.get("shard")
    return None if shard is None else shard.window_rows


class Consensus(nn.Module):
    """Experts + router (or fixed weights) as one module, for training on the composed loss."""

    def __init__(self, experts: Sequence[ModalityExpert], router: Router | None, fixed_weights: Sequence[float] | None = None,
                 prior: ModalityExpert | None = None, prior_strength: float = 1.0, gate: SilenceGate | None = None):
        super().__init__()
        self.experts = nn.ModuleList(experts)
        self.router = router
        self.fixed = None if fixed_weights is None else manual_subpolicy_weights(fixed_weights, experts)
        self.prior = prior  # frozen state expert divided out of the product (see policy/composed.py)
        self.prior_strength = float(prior_strength)
        self.prior_c = 0.0 if prior is None else self.prior_strength * (len(experts) - 1)
        self.gate = gate  # train under the silence gate the policy will sample with
        if gate is not None:
            gate.check_experts(experts)

    def losses(self, obs: dict, actions: torch.Tensor, gen: torch.Generator, draws: int = 1, shard: Shard | None = None):
        """(L_composed, [sum_j L_ij per expert], mean consensus weight per expert).

        draws > 1: every window noised `draws` times, its observation encoded once (as `ModalityExpert.loss`).
        shard: under data parallelism, this rank's rows of the global batch (the noise is the global batch's).
        """
        noise, k, a_k = training_draws(self.experts[0].schedule, self.experts[0].normalize_actions(actions), gen, draws,
                                       shard)
        eps_ij, embeddings = [], []
        for e in self.experts:
            with drawing_rows(e, None if shard is None else shard.window_rows):  # crops as one process draws them
                conds = [c.repeat(draws, 1) for c in e.conditions(e.normalize_obs(obs))]
            embeddings.append(ModalityExpert.embedding(conds))
            eps_ij.append(e.eps_subpolicies(a_k, k, conds))  # (K, B * draws, T, A)
        if self.router is not None:
            w = self.router(embeddings, k=k)
        else:
            w = [wi.to(a_k.device).expand(a_k.shape[0], -1) for wi in self.fixed]
        in_use = torch.full((a_k.shape[0],), float(len(self.experts)), device=a_k.device)
        if self.gate is not None:  # as the policy samples: silent experts out, the rest renormalized, per window
            w, gated = gate_weights(w, self.gate.silent(self.experts, obs).to(a_k.device).repeat(draws, 1))
            in_use = in_use - gated.sum(-1)
        eps_m, c, n_prior = torch.cat(eps_ij), None, 0
        if self.prior is not None and self.prior_c > 0:
            with torch.no_grad():
                conds0 = [c0.repeat(draws, 1) for c0 in self.prior.conditions(self.prior.normalize_obs(obs))]
                eps_m = torch.cat([eps_m, self.prior.eps_subpolicies(a_k, k, conds0)])
            c, n_prior = prior_coefficient(self.prior_strength, in_use), len(self.prior.subpolicies)
        eps = composed_noise(eps_m, member_coefficients(w, c, n_prior))  # the policy's composition, policy/composition.py
        composed = F.mse_loss(eps, noise)
        own = [sum(F.mse_loss(ei[j], noise) for j in range(ei.shape[0])) for ei in eps_ij]
        mean_w = torch.stack([wi.sum(-1).mean() for wi in w]).detach()
        return composed, own, mean_w


def train_router(expert_paths: Sequence[str | os.PathLike], data: str | os.PathLike, router_out: str | os.PathLike,
                 *, variant: str = "modality", train_cfg: TrainConfig | None = None, console: Console | None = None,
                 show_progress: bool = True, hidden: int = 128, prior: ExpertFile | None = None,
                 prior_strength: float = 1.0, gate: SilenceGate | None = None,
                 camera_dropout: float = 0.0, tactile_noise: float = 0.0,
                 windows: str = "router") -> tuple[list[ExpertFile], Router, TrainResult]:
    """Fit a router on frozen experts by minimizing MSE(sum_i w_i eps_i, noise) over the dataset
    (with a prior: the prior-corrected composition of policy/composed.py; with a ``gate``: the
    weights gated as the policy will gate them, so silent windows train only the other experts' weights;
    with ``camera_dropout``: training windows lose a camera at that rate, as train-expert's, so the router
    sees what one blacked-out camera does to the experts; with ``tactile_noise``: the pads of training windows
    get noise up to that level, as train-expert's, so the router sees what a noise floor does to them).
    ``windows`` "router" (the default) fits on the demos the dataset holds out from the experts
    (mask/train_router, collect --router-fraction) where it has them, else on every training demo; "all" on
    every training demo, the windows the frozen experts were trained on too."""
    tcfg = train_cfg or TrainConfig(steps=300)
    tcfg.check()  # resolves the device the experts load onto
    experts = [load_expert(p, tcfg.device) for p in expert_paths]
    router, result = fit_router(experts, data, router_out, variant=variant, train_cfg=tcfg, console=console,
                                show_progress=show_progress, hidden=hidden, prior=prior, prior_strength=prior_strength,
                                gate=gate, camera_dropout=camera_dropout, tactile_noise=tactile_noise, windows=windows)
    return experts, router, result


def fit_router(experts: Sequence[ExpertFile], data: str | os.PathLike, router_out: str | os.PathLike, *,
               variant: str = "modality", train_cfg: TrainConfig | None = None, console: Console | None = None,
               show_progress: bool = True, hidden: int = 128, prior: ExpertFile | None = None,
               prior_strength: float = 1.0, gate: SilenceGate | None = None,
               camera_dropout: float = 0.0, tactile_noise: float = 0.0,
               windows: str = "router") -> tuple[Router, TrainResult]:
    """`train_router` on experts already loaded."""
    if windows not in ROUTER_WINDOWS:
        raise ConsensusError(f"router windows must be 'router' or 'all', got {windows!r}")
    tcfg = train_cfg or TrainConfig(steps=300)
    tcfg.check()
    check_prior(prior, prior_strength)
    check_compatible(list(experts) + ([prior] if prior is not None else []))
    keys = sorted({k for ef in experts for k in ef.expert.obs_keys if k != ROBOT_STATE_KEY})
    aug = Augmentation.from_options(camera_dropout, tactile_noise)
    cameras, pads = aug.keys(keys)
    cfg0 = experts[0].expert.cfg
    splits = load_splits(data, keys, ExpertConfig(modality=cfg0.modality, obs_keys=keys, horizon=cfg0.horizon,
                                                  n_obs_steps=cfg0.n_obs_steps, n_action_steps=cfg0.n_action_steps,
                                                  action_dim=cfg0.action_dim), windows=windows)
    for ef in experts:
        ef.expert.requires_grad_(False).eval()
    router = seeded_init(tcfg.seed, lambda: Router([ef.expert.embedding_dim for ef in experts],
                                                   [len(ef.expert.subpolicies) for ef in experts], variant, hidden=hidden))
    if prior is not None:
        prior.expert.requires_grad_(False).eval()
    model = Consensus([ef.expert for ef in experts], router, prior=None if prior is None else prior.expert,
                      prior_strength=prior_strength, gate=gate)

    class _RouterOnly(nn.Module):  # the trainer optimizes (and averages) the router alone
        def __init__(self):
            super().__init__()
            self.router = router

    holder = _RouterOnly()

    def loss_fn(m, batch, gen):
        model.router = m.router
        for e in model.experts:
            e.eval()  # frozen experts: centre crops, no dropout of any kind
        obs = aug.apply(batch["obs"], cameras, pads, rows=window_rows(batch)) if m.training else batch["obs"]
        composed, _, w = model.losses(obs, batch["action"], gen, draws=tcfg.noise_draws, shard=batch.get("shard"))
        return composed, {"weights": [round(float(x), 4) for x in w]}

    trainer = Trainer(holder, loss_fn, splits.train, splits.valid, tcfg, label=f"router ({variant})",
                      console=console, show_progress=show_progress)
    log_dir, curve = log_paths(router_out)  # <router>.tb/ and <router>.loss.png
    ema_holder, result = trainer.fit(state_path=None, log_dir=log_dir, curve_path=curve)
    check_finite(ema_holder.router, "the router", router_out)
    spread = router_weight_spread([ef.expert for ef in experts], ema_holder.router.eval(),
                                  splits.valid or splits.train, seed=tcfg.seed)
    result.extra["weight_spread"] = spread
    extra = {} if prior is None else {"prior": prior.path.name, "prior_sha256": prior.sha256, "prior_strength": prior_strength}
    extra.update(options_set(**gate_options(gate), **aug.options()))
    if is_main_process():
        save_router(router_out, ema_holder.router, experts, training_provenance(splits, tcfg, result, weight_spread=spread, **extra))
    return ema_holder.router, result


DEAD_ROUTER_SPREAD = 1e-3


def router_weight_spread(experts: Sequence[ModalityExpert], router: Router, sampler, n: int = 128,
                         seed: int = 0) -> list[float]:
    """Std over observation windows of each expert's consensus weight. A spread near 0 means the router
    ignores its input: a constant weighting, e.g. a hidden layer killed by too high a learning rate."""
    idx = np.random.default_rng(seed).choice(len(sampler), size=min(n, len(sampler)), replace=False)
    param = next(iter(experts[0].parameters()), None)
    device = param.device if param is not None else torch.device("cpu")
    obs = to_tensors(sampler.batch(np.sort(idx))["obs"], device)
    with torch.no_grad():
        embs = [ModalityExpert.embedding(e.conditions(e.normalize_obs(obs))) for e in experts]
        k = None
        if router.per_step:
            gen = torch.Generator().manual_seed(seed)
            k = torch.randint(0, experts[0].schedule.num_train_steps, (len(idx),), generator=gen).to(device)
        w = router(embs, k=k)
    return [round(float(wi.sum(-1).std()), 6) for wi in w]


def train_joint(data: str | os.PathLike, modalities: Sequence[str], out_dir: str | os.PathLike, *,
                router: str = "learned", variant: str = "modality", expert_loss_weight: float = 1.0,
                size: str = "small", num_subpolicies: int = 2, views: str = "modality",
                train_cfg: TrainConfig | None = None, sampler: SamplerConfig = SamplerConfig("ddim", 16),
                console: Console | None = None, show_progress: bool = True,
                init: Sequence[str | os.PathLike] | None = None,
                state_fields: Sequence[str] | None = None, gate: SilenceGate | None = None,
                camera_dropout: float = 0.0, tactile_noise: float = 0.0, resume: bool = False,
                name: Callable[[str], str] = str) -> tuple[Path, TrainResult]:
    """Train all experts and the router end to end; write one .st per expert, the router and the manifest.

    ``init``: one expert file per modality, in the same order, to start from instead of a random
    initialisation (fine-tune separately trained experts together); the networks, their sizes and their
    normalization then come from those files: ``size``, ``num_subpolicies`` and ``views`` are unused, and
    ``state_fields`` is refused. ``state_fields``: the robot-state fields every expert reads
    (empty: all), as ``train-expert --state-fields``. ``gate``: train under the silence gate and
    write it into the manifest (an extension, see policy/composed.py). ``camera_dropout``: training windows
    lose one camera at that rate; ``tactile_noise``: their pads get noise up to that level (both
    data/augment.py). ``resume``: continue from the state saved in ``out_dir/train.state`` by an interrupted
    run of the same training. ``name`` spells an option in errors as the caller does (the CLI: its flag)."""
    tcfg = train_cfg or TrainConfig()
    tcfg.check()  # the device first: a missing GPU is one line before any data is read
    if router not in ("learned", "equal"):
        raise ConsensusError(f"{name('router')} must be 'learned' or 'equal' for joint training, got '{router}'")
    check_number(expert_loss_weight, name("expert_loss_weight"), low=0)
    if not modalities:
        raise ConsensusError(f"{name('modalities')} is empty: name at least one, e.g. rgb,tactile")
    if init is not None and state_fields:
        raise ConsensusError(f"{name('state_fields')} cannot be combined with {name('init')}: the robot-state fields "
                             "come from the init experts (train them with the fields they should read)")
    out_dir = Path(out_dir)
    with DemoDataset(data) as ds:
        keys_per = [select_obs_keys(m, ds.obs_keys, str(data)) for m in modalities]
    aug = Augmentation.from_options(camera_dropout, tactile_noise)
    cameras, pads = aug.keys([k for ks in keys_per for k in ks])
    names = [m if ":" not in m else "_".join(split_modality_spec(m)[1]) for m in modalities]  # file stems
    if len(set(names)) != len(names):
        raise ConsensusError(f"{name('modalities')} names a modality twice ({modalities}); give each expert its own keys, "
                             "e.g. features:features_a,features:features_b")
    starts = load_init_experts(init, modalities, keys_per, tcfg.device, name) if init is not None else []
    cfgs = ([ef.expert.cfg for ef in starts] if starts else
            [ExpertConfig.with_size(size, modality=split_modality_spec(m)[0], obs_keys=ks,
                                    num_subpolicies=num_subpolicies, views=views,
                                    state_fields=tuple(state_fields or ()))
             for m, ks in zip(modalities, keys_per)])
    read_cfg = dataclasses.replace(cfgs[0]) if starts else cfgs[0]  # load_splits sets action_dim from the data
    splits = load_splits(data, sorted({k for ks in keys_per for k in ks}), read_cfg, windows="all")  # trained together
    if starts:
        if read_cfg.action_dim != cfgs[0].action_dim:
            raise ConsensusError(f"the dataset '{data}' has {read_cfg.action_dim}-d actions, but the init experts "
                                 f"predict {cfgs[0].action_dim}-d ones: start from experts trained on this task")
        experts = [ef.expert.train().requires_grad_(True) for ef in starts]
    else:
        for c in cfgs:
            c.action_dim = cfgs[0].action_dim
        schedule = NoiseSchedule()
        experts = [seeded_init(tcfg.seed + i, lambda c=c: ModalityExpert(c, splits.obs_shapes, splits.stats, schedule))
                   for i, c in enumerate(cfgs)]
    r = (seeded_init(tcfg.seed, lambda: Router([e.embedding_dim for e in experts], [len(e.subpolicies) for e in experts],
                                               variant))
         if router == "learned" else None)
    model = Consensus(experts, r, fixed_weights=None if r is not None else [1.0 / len(experts)] * len(experts),
                      gate=gate)

    def loss_fn(m, batch, gen):
        obs = aug.apply(batch["obs"], cameras, pads, rows=window_rows(batch)) if m.training else batch["obs"]
        composed, own, w = m.losses(obs, batch["action"], gen, draws=tcfg.noise_draws, shard=batch.get("shard"))
        total = composed + expert_loss_weight * sum(own)
        return total, {"composed": round(float(composed.detach()), 5), "weights": [round(float(x), 4) for x in w]}

    trainer = Trainer(model, loss_fn, splits.train, splits.valid, tcfg, label=f"joint {'+'.join(names)}",
                      console=console, show_progress=show_progress)
    log_dir, curve = log_paths(out_dir / "train")  # train.tb/ and train.loss.png beside train.state
    ema_model, result = trainer.fit(state_path=out_dir / "train.state", resume=resume, log_dir=log_dir,
                                    curve_path=curve)
    manifest = out_dir / "policy.json"
    if not is_main_process():  # under torchrun, rank 0 alone writes
        return manifest, result
    check_finite(ema_model, "the joint model", out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    extra = {"init": [{"path": ef.path.name, "sha256": ef.sha256} for ef in starts]} if starts else {}
    extra.update(options_set(noise_draws=tcfg.noise_draws, **gate_options(gate), **aug.options()))
    prov = training_provenance(splits, tcfg, result, joint=True, expert_loss_weight=expert_loss_weight, router=router,
                               **extra)
    files = []
    for m, e in zip(names, ema_model.experts):
        p = out_dir / f"{m}.st"
        save_expert(p, e, prov)
        files.append(ExpertFile(expert=e, path=p, sha256=sha256_file(p), provenance=prov))
    if r is not None:
        rp = out_dir / "policy.router.st"
        save_router(rp, ema_model.router, files, prov)
        write_manifest(manifest, files, router_path=rp, router_variant=variant, sampler=sampler,
                       n_action_steps=experts[0].cfg.n_action_steps, gate=gate)
    else:
        write_manifest(manifest, files, weights=[1.0 / len(files)] * len(files), sampler=sampler,
                       n_action_steps=experts[0].cfg.n_action_steps, gate=gate)
    return manifest, result


def load_init_experts(paths: Sequence[str | os.PathLike], modalities: Sequence[str], keys_per: Sequence[Sequence[str]],
                      device: str = "cpu", name: Callable[[str], str] = str) -> list[ExpertFile]:
    """The expert files joint training starts from: one per modality, each of that modality and reading
    exactly the keys the dataset gives that modality, all sharing schedule, chunk shape and action normalization."""
    if len(paths) != len(modalities):
        raise ConsensusError(f"{name('init')} names {len(paths)} expert files for {len(modalities)} modalities "
                             f"({', '.join(modalities)}): give one file per modality, in the same order")
    files = [load_expert(p, device) for p in paths]
    for ef, m, keys in zip(files, modalities, keys_per):
        want = split_modality_spec(m)[0]
        if ef.modality != want:
            raise ConsensusError(f"{name('init')} file '{ef.path}' is a {ef.modality} expert, but its place in "
                                 f"{name('modalities')} is {m}: list the files in the order of the modalities")
        own = sorted(k for k in ef.expert.obs_keys if k != ROBOT_STATE_KEY)
        if own != sorted(keys):
            raise ConsensusError(f"{name('init')} file '{ef.path}' reads {own}, but the dataset gives "
                                 f"{m} the keys {sorted(keys)}: start from an expert trained on this kind of data")
    check_compatible(files)
    return files
