"""The composed policy: at every denoising step k

    eps(a^k, s, k) = sum_i w_i(s) eps_i(a^k, m_i, k),   eps_i = (1/K_i) sum_j eps_ij

or, with a sub-policy router, sum_ij w_ij eps_ij. The consensus weights come from a manifest: manual
values or a learned router, computed once per chunk from the observation history (per step k for the
`timestep` router). A single expert file is the N = 1 case.

Experts whose modality is missing at run time (key absent, or flagged failed) are dropped and the
remaining weights renormalized; so are, per sample, experts whose sensor streams the optional health check
(policy/health.py, ``health=``) finds faulty (NaN, frozen, black), with a fail-safe hold when none is left.

The consensus weights, the gate's renormalization, the prior correction and the weighted sum live in
policy/composition.py (shared with the composed training loss); the silence gate in policy/gate.py.
This module holds the policy a robot loop runs: observation queues, encoders once per chunk, and the
sampler driving the composed noise predictor, on the stacked path (every sub-policy of every expert as
one network per architecture, networks/stacked.py) or the reference path (the plain loop).
"""

from __future__ import annotations

import os
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from consensus_cli.data.keys import ROBOT_STATE_KEY
from consensus_cli.diffusion import SamplerConfig, sample, timesteps
from consensus_cli.diffusion.samplers import Generators
from consensus_cli.networks.stacked import StackedUnet1D, architecture
from consensus_cli.networks.unet import ConditionalUnet1D
from consensus_cli.errors import ConsensusError
from consensus_cli.policy.expert import ModalityExpert, to_tensors
from consensus_cli.policy.expert_file import ExpertFile, load_expert
from consensus_cli.policy.composition import (check_prior, composed_noise, manual_subpolicy_weights,  # noqa: F401
                                              member_coefficients, prior_coefficient, prior_corrected, renormalize)
from consensus_cli.policy.gate import SilenceGate, gate_options, gate_weights, silent_experts
from consensus_cli.policy.health import HealthCheck, HealthMonitor
from consensus_cli.policy.manifest import (apply_action_stats, check_compatible, load_manifest_experts,
                                           load_manifest_prior, load_manifest_router, normalize_weights,
                                           read_gate, read_manifest, read_sampler)

__all__ = ["ComposedPolicy", "ChunkResult", "Composition", "EpisodeState", "load_policy",
           # re-exported from their homes (policy/composition.py, policy/gate.py) for existing imports
           "SilenceGate", "check_prior", "gate_options", "gate_weights", "manual_subpolicy_weights",
           "prior_corrected", "silent_experts"]

# perturbation hook used by the importance analysis: (obs key, normalized input) -> perturbed input
InputTransform = Callable[[str, Tensor], Tensor]


@dataclass
class ChunkResult:
    actions: np.ndarray  # (B, horizon, action_dim), unnormalized
    weights: np.ndarray  # (B, N) consensus weight per expert (summed over sub-policies), first step
    subpolicy_weights: list[np.ndarray]  # per expert (B, K_i)
    dropped: list[str] = field(default_factory=list)
    modalities: list[str] = field(default_factory=list)
    prior_coefficients: np.ndarray | None = None  # (B,) c of the prior correction, with a prior
    gated: np.ndarray | None = None  # (B, N) experts the silence gate left out, with the gate
    faulty: np.ndarray | None = None  # (B, N) experts the health check dropped (faulty sensor streams), with faults

    def info_of(self, b: int) -> dict:
        """What a robot loop records about sample b's chunk: weights, prior coefficient, gated, dropped."""
        info: dict = {"weights": dict(zip(self.modalities, self.weights[b].round(4).tolist()))}
        if self.prior_coefficients is not None and float(self.prior_coefficients[b]) > 0:
            info["prior_coefficient"] = round(float(self.prior_coefficients[b]), 4)
        if self.gated is not None:
            info["gated"] = [m for m, g in zip(self.modalities, self.gated[b].tolist()) if g]
        if self.faulty is not None and self.faulty[b].any():
            info["faulty"] = [m for m, f in zip(self.modalities, self.faulty[b].tolist()) if f]
        if self.dropped:
            info["dropped"] = list(self.dropped)
            info["note"] = f"dropped {', '.join(self.dropped)} (missing or failed); remaining weights renormalized"
        return info

    @property
    def info(self) -> dict:
        """info_of(0): the first (or only) sample's."""
        return self.info_of(0)


class ComposedPolicy:
    """Sampling from the product of modality experts, with the queues a robot loop needs."""

    def __init__(self, experts: Sequence[ExpertFile], weights: Sequence[float] | None = None, router=None,
                 sampler: SamplerConfig = SamplerConfig("ddim", 16), n_action_steps: int | None = None,
                 device: str = "cpu", manifest_path: Path | None = None, prior: ExpertFile | None = None,
                 prior_strength: float = 1.0, gate: SilenceGate | None = None, health: HealthCheck | None = None):
        if not experts:
            raise ConsensusError("a composed policy needs at least one expert")
        if (weights is None) == (router is None):
            raise ConsensusError("give either manual weights or a router, not both or neither")
        self.expert_files = list(experts)
        self.experts = [ef.expert for ef in experts]
        ref = self.experts[0].cfg
        self.horizon, self.action_dim, self.n_obs_steps = ref.horizon, ref.action_dim, ref.n_obs_steps
        self.n_action_steps = n_action_steps or ref.n_action_steps
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ConsensusError(f"n_action_steps {self.n_action_steps} exceeds horizon - n_obs_steps + 1 = "
                                 f"{self.horizon - self.n_obs_steps + 1}")
        self.schedule = self.experts[0].schedule
        self.weights = None if weights is None else [float(w) for w in weights]
        if self.weights is not None and len(self.weights) != len(self.experts):
            raise ConsensusError(f"{len(self.weights)} weights for {len(self.experts)} experts: give one per expert")
        self.router = router
        check_prior(prior, prior_strength)
        self.prior = None if prior is None else prior.expert
        self.prior_strength = float(prior_strength)
        self.gate = gate
        if gate is not None:
            gate.check_experts(self.experts)
        self.sampler = sampler
        self.device = device
        self.manifest_path = manifest_path
        self.action_normalizer = self.experts[0].normalizers["actions"]
        self.obs_keys = sorted({k for e in self.experts + ([self.prior] if self.prior else []) for k in e.obs_keys})
        self.modalities = [e.cfg.modality for e in self.experts]
        prov = experts[0].provenance
        self.task = prov.get("task")
        self.train_seeds = sorted({s for ef in experts for s in ef.provenance.get("collection_seeds", [])})
        self.failed: set[str] = set()
        self.reference = False  # True: sample with the plain per-sub-policy loop (the stacked path's reference)
        self.health = health  # the sensor health check (policy/health.py): None, off (the default)
        self._stacks: dict[tuple, list] = {}  # stacked U-Nets per set of members in use (weights snapshotted)
        self.reset()

    @property
    def parameters(self) -> int:
        """Every parameter the policy samples with: its experts', its prior's and its router's."""
        from consensus_cli.networks import count_parameters

        nets = self.experts + [n for n in (self.prior, self.router) if n is not None]
        return int(sum(count_parameters(n) for n in nets))

    # --- construction -------------------------------------------------------------------------------
    @classmethod
    def from_expert_file(cls, path: str | os.PathLike, device: str = "cpu", **kw) -> "ComposedPolicy":
        return cls([load_expert(path, device)], weights=[1.0], device=device, **kw)

    @classmethod
    def from_manifest(cls, path: str | os.PathLike, device: str = "cpu") -> "ComposedPolicy":
        """The policy a manifest describes: its experts and prior (hashes checked), shared action stats,
        manual weights or router, sampler, gate."""
        m = read_manifest(path)
        experts = load_manifest_experts(path, m, device)
        prior, strength = load_manifest_prior(path, m, device)
        stats = m.get("action_stats")
        check_compatible(experts + ([prior] if prior else []), stats)
        if stats is not None:
            apply_action_stats(experts + ([prior] if prior else []), stats)
        kw = dict(sampler=read_sampler(path, m), n_action_steps=m.get("n_action_steps"), device=device,
                  manifest_path=Path(path), prior=prior, prior_strength=strength if prior is not None else 1.0,
                  gate=read_gate(path, m))
        router = load_manifest_router(path, m, experts, device)
        if router is not None:
            return cls(experts, router=router, **kw)
        values, _ = normalize_weights(m["weights"]["values"], len(experts))
        return cls(experts, weights=values, **kw)

    # --- consensus weights --------------------------------------------------------------------------
    @property
    def gate_silent(self) -> bool:
        return self.gate is not None

    @property
    def gate_threshold(self) -> float:
        return self.gate.threshold if self.gate is not None else 0.0

    @property
    def gate_closed_width(self) -> float:
        return self.gate.closed_width if self.gate is not None else 0.0

    @property
    def gate_dead_camera(self) -> bool:
        return self.gate is not None and self.gate.dead_camera

    def available(self, obs_keys: set[str]) -> list[bool]:
        """Expert i is usable when all its keys are present and its modality is not flagged failed."""
        return [all(k in obs_keys for k in e.obs_keys) and not (set(e.cfg.modalities) & self.failed)
                for e in self.experts]

    def subpolicy_weights(self, embeddings: list[Tensor | None], keep: list[bool], k: Tensor | None, B: int,
                           silent: Tensor | None = None, faults: np.ndarray | None = None):
        """The consensus weights the policy samples with, [(B, K_i)] per expert: the manual weights
        renormalized over the usable experts (``keep``), or the router's for these expert embeddings (at
        denoising step ``k`` for a per-step router); then the health check's drop and the silence gate."""
        if self.router is None:
            w = [wi.to(self.device).expand(B, -1) for wi in manual_subpolicy_weights(self.weights, self.experts)]
            w = renormalize(w, keep)
        else:
            w = self.router(embeddings, k=k, available=keep)
        if faults is not None:
            w = self._drop_faulty(w, embeddings, keep, k, faults)
        return w if silent is None else gate_weights(w, silent)[0]

    def _drop_faulty(self, w: list[Tensor], embeddings: list[Tensor | None], keep: list[bool], k: Tensor | None,
                     faults: np.ndarray) -> list[Tensor]:
        """The health check's drop: sample b's faulty experts (``faults[b, i]``) get weight 0 and the rest
        renormalize, as if those experts were missing (manual weights through ``renormalize``; the router
        without their embeddings), each such sample on its own. Samples without a fault keep their weights
        untouched (so a fault in one row never changes another's bits), and so do samples whose every expert
        is faulty (or whose healthy experts all have weight 0): the fail-safe holds those, their chunk is
        thrown away."""
        rows = [b for b in range(faults.shape[0]) if faults[b].any()
                and sum(float(wi[b].sum()) for wi, kp, f in zip(w, keep, faults[b]) if kp and not f) > 0]
        if not rows:
            return w
        w = [wi.clone() for wi in w]
        for b in rows:
            keep_b = [bool(kp and not f) for kp, f in zip(keep, faults[b])]
            if self.router is None:
                wb = renormalize([wi[b:b + 1] for wi in w], keep_b)
            else:
                wb = self.router([e[b:b + 1] if (e is not None and kb) else None for e, kb in zip(embeddings, keep_b)],
                                 k=None if k is None else k[b:b + 1], available=keep_b)
            for wi, x in zip(w, wb):
                wi[b] = x[0]
        return w

    # --- sampling -----------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_chunk(self, obs_history: dict[str, np.ndarray], generator: Generators = None,
                      noise: Tensor | None = None, transform: InputTransform | None = None,
                      reference: bool | None = None, faults: np.ndarray | None = None) -> ChunkResult:
        """Sample one action chunk from {key: (n_obs, ...)} or batched {key: (B, n_obs, ...)} history.

        ``generator``: one for the batch, or one per sample (then sample b draws what a batch of one with
        generator b draws). ``reference`` (default: the policy's ``reference`` attribute, False) runs the
        plain per-sub-policy loop instead of the stacked U-Nets; both give the same prediction up to float
        rounding. ``faults`` ((B, N) bool, the health check's): expert i is dropped from sample b's consensus
        where ``faults[b, i]``, its inputs in that sample made finite first."""
        chunk = self.composition(obs_history, transform, reference, faults)
        a0 = sample(chunk.eps, (chunk.batch, self.horizon, self.action_dim), self.schedule, self.sampler,
                    generator=generator, device=self.device, noise=noise)
        actions = self.action_normalizer.unnormalize(a0).cpu().numpy()
        sub = [wi.cpu().numpy() for wi in chunk.first_weights[0]]
        per_expert = np.stack([s.sum(-1) for s in sub], -1)
        return ChunkResult(actions=actions, weights=per_expert, subpolicy_weights=sub, dropped=chunk.dropped,
                           modalities=list(self.modalities), prior_coefficients=chunk.prior_coefficients,
                           gated=chunk.gated, faulty=chunk.faulty)

    @torch.no_grad()
    def composition(self, obs_history: dict[str, np.ndarray], transform: InputTransform | None = None,
                    reference: bool | None = None, faults: np.ndarray | None = None) -> "Composition":
        """Encode the history once and return the composed noise predictor eps(a^k, k) of this chunk."""
        batched = self._is_batched(obs_history)
        obs = {k: (v if batched else v[None]) for k, v in obs_history.items()}
        if faults is not None:
            faults = np.asarray(faults, dtype=bool).reshape(len(next(iter(obs.values()))), len(self.experts))
            faults = faults if faults.any() else None
        if faults is not None:  # a faulty stream's NaN must not reach the sums: 0 x NaN is NaN
            obs = {k: _finite_rows(v, np.flatnonzero(faults.any(-1))) for k, v in obs.items()}
        keep = self.available(set(obs))
        dropped = [m for m, kp in zip(self.modalities, keep) if not kp]
        if not any(keep):
            raise ConsensusError(f"no expert can run: observations {sorted(obs)} lack every expert's keys "
                                 f"({[e.obs_keys for e in self.experts]}) or all modalities are flagged failed")
        tens = to_tensors({k: v for k, v in obs.items() if k in self.obs_keys}, self.device)
        B = next(iter(tens.values())).shape[0]
        conds: list[list[Tensor] | None] = []
        gate_obs = dict(obs)  # what the gate reads: raw, or a transformed input mapped back to raw units
        for e, kp in zip(self.experts, keep):
            if not kp:
                conds.append(None)
                continue
            nobs = e.normalize_obs(tens)
            if transform is not None:
                moved = {key: transform(key, x) for key, x in nobs.items()}
                for key in moved if self.gate is not None else ():  # only a gate reads them back
                    if moved[key] is not nobs[key] and key != ROBOT_STATE_KEY:
                        gate_obs[key] = e.unnormalize_input(key, moved[key])
                nobs = moved
            conds.append(e.conditions(nobs))
        embeddings = [None if c is None else ModalityExpert.embedding(c) for c in conds]
        timestep_router = self.router is not None and self.router.per_step
        fixed = None if timestep_router else self.subpolicy_weights(embeddings, keep, None, B, faults=faults)
        silent = None
        if self.gate is not None:  # the gate, fixed per chunk: silent experts, where an expert with weight is left
            ref = fixed if fixed is not None else self.subpolicy_weights(
                embeddings, keep, torch.zeros(B, dtype=torch.long, device=self.device), B, faults=faults)
            quiet = self.gate.silent(self.experts, gate_obs, keep).to(self.device)
            gated, silent = gate_weights(ref, quiet)
            fixed = gated if fixed is not None else None
        first: list = []
        in_use = torch.full((B,), float(sum(keep)), device=self.device)
        if silent is not None:
            in_use = in_use - silent.sum(-1)
        if faults is not None:  # the experts dropped for a fault are not in use either (a fail-safe row keeps one)
            in_use = (in_use - torch.as_tensor(faults & np.asarray(keep), device=self.device).sum(-1)).clamp_min(1)
        c_prior = prior_coefficient(self.prior_strength, in_use) if self.prior is not None else torch.zeros(B, device=self.device)
        prior_cond = self.prior.conditions(self.prior.normalize_obs(tens)) if bool(torch.any(c_prior > 0)) else None

        w_of = (lambda k: fixed) if fixed is not None else (
            lambda k: self.subpolicy_weights(embeddings, keep, k, B, silent, faults))
        members = [(("expert", i, j), sp, c[j]) for i, (e, c) in enumerate(zip(self.experts, conds)) if c is not None
                   for j, sp in enumerate(e.subpolicies)]
        if prior_cond is not None:
            members += [(("prior", 0, j), sp, prior_cond[j]) for j, sp in enumerate(self.prior.subpolicies)]
        use_reference = self.reference if reference is None else reference
        if use_reference or not all(isinstance(getattr(sp, "noise_pred", None), ConditionalUnet1D) for _, sp, _ in members):
            eps_fn = self._reference_eps(conds, w_of, first, prior_cond, c_prior)
        else:
            eps_fn = self._stacked_eps(members, w_of, first, prior_cond is not None, c_prior)

        return Composition(eps_fn, B, dropped, first,
                           c_prior.cpu().numpy() if self.prior is not None else None,
                           None if silent is None else silent.cpu().numpy(), faults)

    def _reference_eps(self, conds, w_of, first: list, prior_cond, c_prior: Tensor) -> Callable[[Tensor, Tensor], Tensor]:
        """The plain loop, expert by expert and sub-policy by sub-policy: what the stacked path must equal."""
        n_prior = len(self.prior.subpolicies) if prior_cond is not None else 0

        def eps_fn(a_k: Tensor, k: Tensor) -> Tensor:
            w = w_of(k)
            if not first:
                first.append(w)
            used = [(e, c, wi) for e, c, wi in zip(self.experts, conds, w) if c is not None]
            eps_m = [e.eps_subpolicies(a_k, k, c) for e, c, _ in used]  # (K_i, B, T, A) each
            if n_prior:
                eps_m.append(self.prior.eps_subpolicies(a_k, k, prior_cond))
            coef = member_coefficients([wi for _, _, wi in used], c_prior if n_prior else None, n_prior)
            return composed_noise(torch.cat(eps_m), coef)

        return eps_fn

    def _stacked_eps(self, members: list, w_of, first: list, with_prior: bool,
                     c_prior: Tensor) -> Callable[[Tensor, Tensor], Tensor]:
        """All sub-policies of all experts (and the prior's) in one stacked U-Net per architecture, with every
        step's FiLM computed up front: eps = sum_m coef_m eps_m, where coef_ij = (1 + c) w_ij for the experts'
        sub-policies and coef_0j = -c / K_0 for the prior's (c = 0 without a prior: the paper's sum)."""
        key = tuple(m[0] for m in members)
        stacks = self._stacks.get(key)
        if stacks is None:
            by_arch: dict[tuple, list[int]] = {}
            for idx, (_, sp, _) in enumerate(members):
                by_arch.setdefault(architecture(sp.noise_pred), []).append(idx)
            stacks = [(StackedUnet1D([members[i][1].noise_pred for i in idx]), idx) for idx in by_arch.values()]
            self._stacks[key] = stacks
        steps = timesteps(self.schedule, self.sampler)
        tables = [st.film_tables(steps, [members[i][2] for i in idx]) for st, idx in stacks]
        order = torch.tensor([i for _, idx in stacks for i in idx], device=self.device)
        n_prior = len(self.prior.subpolicies) if with_prior else 0
        used = sorted({i for (kind, i, _), _, _ in members if kind == "expert"})

        def eps_fn(a_k: Tensor, k: Tensor) -> Tensor:
            w = w_of(k)
            if not first:
                first.append(w)
            coef = member_coefficients([w[i] for i in used], c_prior if with_prior else None, n_prior)
            step = int(k[0])
            eps_m = torch.cat([st(a_k, tab[step]) for (st, _), tab in zip(stacks, tables)])  # (M, B, T, A), stack order
            return composed_noise(eps_m, coef.index_select(0, order))  # sum_m coef_m eps_m

        return eps_fn

    def _is_batched(self, obs: dict[str, np.ndarray]) -> bool:
        for e in self.experts:
            for k in e.obs_keys:
                if k in obs:
                    return obs[k].ndim == len(e.obs_shapes[k]) + 2
        return False

    # --- the robot loop -----------------------------------------------------------------------------
    def reset(self, seed: int = 0) -> None:
        """Clear the queues and reseed the sampler noise: the same seed gives the same rollout."""
        self.state = self.new_episode(seed)

    @property
    def last_info(self) -> dict:
        return self.state.last_info

    @last_info.setter
    def last_info(self, value: dict) -> None:
        self.state.last_info = value

    def new_episode(self, seed: int = 0) -> "EpisodeState":
        """A fresh robot-loop state (history, action queue, noise generator seeded with ``seed``; with the health
        check, a fresh sensor health monitor)."""
        health = None if self.health is None else self.health.monitor(
            [(m, e.obs_keys) for m, e in zip(self.modalities, self.experts)],
            None if self.weights is None else [w > 0 for w in self.weights])
        return EpisodeState(deque(maxlen=self.n_obs_steps), deque(),
                            torch.Generator(device=self.device).manual_seed(int(seed)), health=health)

    def set_failed(self, modalities: Sequence[str]) -> None:
        """Flag modalities as failed sensors: their experts are dropped from the next chunk on."""
        self.failed = set(modalities)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """One action; a new chunk is sampled when the action queue is empty."""
        return self.act_many([self.state], [obs])[0]

    def act_many(self, states: Sequence["EpisodeState"], observations: Sequence[dict]) -> list[np.ndarray]:
        """One action for each of several robot loops stepped together (lockstep evaluation).

        Every loop whose action queue is empty gets its chunk from one batched ``predict_chunk`` (one per
        set of observation keys), each sample with its own generator: loop e draws exactly what it would
        draw alone, so E loops stepped together reproduce E loops run one after another.

        With the health check (``self.health``) every loop's monitor sees its observation first; a chunk drops
        the experts faulty at that moment. A loop whose every expert is faulty holds position (the fail-safe,
        policy/health.py) instead of taking its chunk, which is still sampled beside the others and thrown
        away, so the other loops' calls keep their shapes."""
        if len(states) != len(observations):
            raise ConsensusError(f"{len(states)} episode states for {len(observations)} observations")
        need: dict[tuple, list[int]] = {}
        hold: set[int] = set()
        for n, (st, obs) in enumerate(zip(states, observations)):
            obs = {k: np.asarray(v) for k, v in obs.items()}
            if st.health is not None:
                st.health.observe(obs)
            if not st.obs:
                for _ in range(self.n_obs_steps - 1):
                    st.obs.append(obs)  # pad the history by repeating the first frame
            st.obs.append(obs)
            if st.actions:
                st.last_info = {**st.last_info, "new_chunk": False}
            else:
                keys = set.intersection(*(set(o) for o in st.obs)) & set(self.obs_keys)
                need.setdefault(tuple(sorted(keys)), []).append(n)
                if st.health is not None and st.health.fail_safe:
                    hold.add(n)
        start = self.n_obs_steps - 1
        for keys, idx in need.items():
            history = {k: np.stack([np.stack([o[k] for o in states[n].obs]) for n in idx]) for k in keys}
            faults = None
            if any(states[n].health is not None for n in idx):
                faults = np.stack([states[n].health.faulty() if states[n].health is not None
                                   else np.zeros(len(self.experts), bool) for n in idx])
            res = self.predict_chunk(history, generator=[states[n].generator for n in idx], faults=faults)
            for b, n in enumerate(idx):
                if n in hold:
                    states[n].last_info = {"weights": {m: 0.0 for m in self.modalities}, "fail_safe": True,
                                           "faulty": list(self.modalities), "new_chunk": False}
                    continue
                states[n].actions.extend(res.actions[b, start:start + self.n_action_steps])
                states[n].last_info = {**res.info_of(b), "new_chunk": True}
        out = []
        for n, st in enumerate(states):
            a = st.health.hold_action(st.last_action) if n in hold else st.actions.popleft().astype(np.float32)
            st.last_action = a
            out.append(a)
        return out


@dataclass
class Composition:
    """One chunk's composed noise predictor: ``eps(a_k, k)`` = sum_ij w_ij eps_ij (gated, prior-corrected), the
    batch size, the experts dropped, the weights of its first call (filled when called), the prior's c per
    sample and the gated experts per sample."""

    eps: Callable[[Tensor, Tensor], Tensor]
    batch: int
    dropped: list[str]
    first_weights: list
    prior_coefficients: np.ndarray | None
    gated: np.ndarray | None
    faulty: np.ndarray | None = None


@dataclass
class EpisodeState:
    """One robot loop's memory: the last n_obs_steps observations, the queued actions of the current chunk,
    the sampler's noise generator and the last chunk's info."""

    obs: deque
    actions: deque
    generator: torch.Generator
    last_info: dict = field(default_factory=dict)
    health: HealthMonitor | None = None  # with the health check: this loop's sensor health (policy/health.py)
    last_action: np.ndarray | None = None  # the action returned last (the fail-safe keeps its gripper command)


def _finite_rows(v: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``v`` with its non-finite values in batch rows ``rows`` set to 0 (a copy; ``v`` itself when finite)."""
    v = np.asarray(v)
    if v.dtype.kind not in "fc" or bool(np.all(np.isfinite(v[rows]))):
        return v
    v = v.copy()
    v[rows] = np.nan_to_num(v[rows], nan=0.0, posinf=0.0, neginf=0.0)
    return v


def load_policy(path: str | os.PathLike, device: str = "cpu") -> ComposedPolicy:
    """A manifest (.json) or a single expert file (.st) as a runnable policy."""
    path = Path(path)
    if not path.exists():
        raise ConsensusError(f"policy '{path}' does not exist: compose one with `consensus compose` or pass an expert .st")
    if path.suffix == ".json":
        return ComposedPolicy.from_manifest(path, device)
    return ComposedPolicy.from_expert_file(path, device)
