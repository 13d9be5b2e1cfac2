"""The composed policy: at every denoising step k

    eps(a^k, s, k) = sum_i w_i(s) eps_i(a^k, m_i, k),   eps_i = (1/K_i) sum_j eps_ij

or, with a sub-policy router, sum_ij w_ij eps_ij. The consensus weights come from a manifest: manual
values or a learned router, computed once per chunk from the observation history (per step k for the
`timestep` router). A single expert file is the N = 1 case.

Experts whose modality is missing at run time (key absent, or flagged failed) are dropped and the
remaining weights renormalized.

Silence gate (an extension, off unless a manifest sets "gate_silent"). An expert whose own inputs (all
its keys but the robot state) are exactly zero over the whole observation window, as a tactile pad is
before contact, is left out of that chunk's composition, per sample, and the remaining weights
renormalize, just as for a missing sensor. With a threshold tau ("gate_threshold", raw units: tactile
pads read [0, 1], images 0..255), silent means no input's magnitude exceeds tau: a sensor with a noise
floor stays gated until a real contact (which drives pads to 1) opens it. With a closed width w
("gate_closed_width", metres), a tactile expert is never gated while the gripper is closed below w:
silence in a closed grip is evidence (the grasp is empty), not a blind sensor. With "gate_dead_camera", an
expert that reads images also sits out while any one of its cameras is silent (black: covered or dead), not
only when all are: a two-camera expert with one camera black is out of its training distribution, so an
expert of the other camera alone (a backup with a small weight) can take over. A silent modality carries no
evidence, but its expert still predicts a (state-only) action, and in the product that prediction pulls
on the others. The gate reads what the experts read, in raw units: noise added to a normalized input (the
importance analysis) is mapped back and can open it, as noise on the sensor itself does. When every expert
of a sample is silent, none is gated.

Prior correction (an extension, off unless a manifest names a prior expert). Every modality expert
also reads the robot state, so the product prod_i p_i(a | m_i, s) counts the state evidence p(a | s)
once per expert. If the modalities are conditionally independent given (a, s), Bayes' rule gives
p(a | m_1..m_N, s) proportional to prod_i p(a | m_i, s) / p(a | s)^(N-1). With a state-only expert eps_0
as the prior and strength lambda in [0, 1] (c = lambda (N - 1), N the experts in use):

    eps = (1 + c) sum_i w_i eps_i - c eps_0

which is Bayes' rule for equal weights and lambda = 1, and the paper's composition for lambda = 0. The
coefficients sum to one, so the prediction keeps the scale of a noise estimate. Where a modality
adds nothing to the state (tactile before contact) its expert cancels against the prior instead of
pulling the product towards the state-only average.
"""

from __future__ import annotations

import math
import os
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from consensus_cli.data.keys import ROBOT_STATE_KEY, ROBOT_STATE_LAYOUT, is_image_key
from consensus_cli.diffusion import SamplerConfig, sample, timesteps
from consensus_cli.diffusion.samplers import Generators
from consensus_cli.networks.stacked import StackedUnet1D, architecture
from consensus_cli.networks.unet import ConditionalUnet1D
from consensus_cli.errors import ConsensusError
from consensus_cli.policy.expert import ModalityExpert, to_tensors
from consensus_cli.policy.expert_file import ExpertFile, load_expert
from consensus_cli.policy.modalities import MODALITIES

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

    def info_of(self, b: int) -> dict:
        """What a robot loop records about sample b's chunk: weights, prior coefficient, gated, dropped."""
        info: dict = {"weights": dict(zip(self.modalities, self.weights[b].round(4).tolist()))}
        if self.prior_coefficients is not None and float(self.prior_coefficients[b]) > 0:
            info["prior_coefficient"] = round(float(self.prior_coefficients[b]), 4)
        if self.gated is not None:
            info["gated"] = [m for m, g in zip(self.modalities, self.gated[b].tolist()) if g]
        if self.dropped:
            info["dropped"] = list(self.dropped)
            info["note"] = f"dropped {', '.join(self.dropped)} (missing or failed); remaining weights renormalized"
        return info

    @property
    def info(self) -> dict:
        """info_of(0): the first (or only) sample's."""
        return self.info_of(0)


def manual_subpolicy_weights(w: Sequence[float], experts: Sequence[ModalityExpert]) -> list[Tensor]:
    """Manual w_i spread evenly over the expert's sub-policies: w_ij = w_i / K_i."""
    return [torch.full((len(e.subpolicies),), float(wi) / len(e.subpolicies)) for wi, e in zip(w, experts)]


def check_prior(prior: ExpertFile | None, strength: float) -> None:
    """Refuse a prior that is not a state expert, or a strength outside [0, 1]."""
    if not 0.0 <= float(strength) <= 1.0:
        raise ConsensusError(f"prior strength must be in [0, 1], got {strength}")
    if prior is not None and prior.expert.cfg.obs_keys:
        raise ConsensusError(f"the prior '{prior.path}' is a {prior.modality} expert reading {prior.expert.cfg.obs_keys}: "
                             "a prior must be a state expert (`consensus train-expert --modality state`)")


def prior_corrected(eps: Tensor, eps_prior: Tensor, c: float | Tensor) -> Tensor:
    """(1 + c) sum_i w_i eps_i - c eps_0, with c = strength x (N - 1): see the module docstring."""
    return (1.0 + c) * eps - c * eps_prior


def gate_weights(weights: list[Tensor], silent: Tensor) -> tuple[list[Tensor], Tensor]:
    """Zero the weights of silent experts, per sample, and renormalize; samples whose remaining weight
    would be zero keep their weights. ``silent`` is (B, N) bool; returns the weights and the (B, N) gate."""
    mass = torch.stack([wi.sum(-1) for wi in weights], -1)  # (B, N)
    gate = silent & ((mass * (~silent)).sum(-1, keepdim=True) > 0)
    w = [wi * (~gate[:, i:i + 1]).to(wi.dtype) for i, wi in enumerate(weights)]
    total = sum(wi.sum(-1) for wi in w)
    return [wi / total.unsqueeze(-1) for wi in w], gate


def _check_gate_option(value: float, gate_silent: bool, flag: str, what: str, units: str) -> float:
    v = float(value)
    if not math.isfinite(v) or v < 0:
        raise ConsensusError(f"{flag} must be a finite number >= 0 ({units}), got {value}")
    if v > 0 and not gate_silent:
        raise ConsensusError(f"{flag} sets {what}: add --gate-silent, or drop it")
    return v


@dataclass(frozen=True)
class SilenceGate:
    """The silence gate's settings (an extension, see the module docstring): ``threshold`` in raw input units
    (0: exactly zero), ``closed_width`` in metres of gripper opening (0: off). A policy or a training run
    without the gate holds None; build one from the command-line options with :meth:`from_options`."""

    threshold: float = 0.0
    closed_width: float = 0.0
    dead_camera: bool = False

    @classmethod
    def from_options(cls, gate_silent: bool, gate_threshold: float = 0.0, gate_closed_width: float = 0.0,
                     gate_dead_camera: bool = False) -> "SilenceGate | None":
        """The gate asked for, validated; None without ``gate_silent`` (then its options must stay unset)."""
        t = _check_gate_option(gate_threshold, gate_silent, "--gate-threshold", "the silence gate's threshold",
                               "raw input units; tactile pads read [0, 1]")
        w = _check_gate_option(gate_closed_width, gate_silent, "--gate-closed-width", "when the gate keeps touch in",
                               "metres of gripper opening; 0: off")
        if not isinstance(gate_dead_camera, bool):
            raise ConsensusError(f"--gate-dead-camera is true or false, got {gate_dead_camera!r}")
        if gate_dead_camera and not gate_silent:
            raise ConsensusError("--gate-dead-camera sets when the gate drops a camera expert: add --gate-silent, or drop it")
        return cls(t, w, gate_dead_camera) if gate_silent else None

    def options(self) -> dict:
        """What manifests and provenance record: the gate, and each setting only when set."""
        out: dict = {"gate_silent": True}
        if self.threshold > 0:
            out["gate_threshold"] = self.threshold
        if self.closed_width > 0:
            out["gate_closed_width"] = self.closed_width
        if self.dead_camera:
            out["gate_dead_camera"] = True
        return out

    def check_experts(self, experts: Sequence[ModalityExpert]) -> None:
        """The dead-camera rule needs an expert that reads a camera; anything else is refused, not ignored."""
        if self.dead_camera and not any(is_image_key(k) for e in experts for k in e.obs_keys):
            raise ConsensusError("--gate-dead-camera leaves out camera experts, but none of the experts reads a "
                                 "camera: drop it")

    def silent(self, experts: Sequence[ModalityExpert], obs: dict, keep: Sequence[bool] | None = None) -> Tensor:
        return silent_experts(experts, obs, keep, self.threshold, self.closed_width, self.dead_camera)

    def describe(self) -> str:
        out = "silent experts gated out" + (f" (threshold {self.threshold:g})" if self.threshold else "")
        out += f", touch kept in below {self.closed_width:g} m of opening" if self.closed_width else ""
        return out + (", a camera expert out while any of its cameras is black" if self.dead_camera else "")


def gate_options(gate: SilenceGate | None) -> dict:
    """``gate.options()``, or nothing without a gate."""
    return gate.options() if gate is not None else {}


def silent_experts(experts: Sequence[ModalityExpert], obs: dict, keep: Sequence[bool] | None = None,
                   threshold: float = 0.0, closed_width: float = 0.0, dead_camera: bool = False) -> Tensor:
    """(B, N) bool: expert i reads only exact zeros (with ``threshold``: magnitudes <= threshold) in its own
    inputs (robot state aside) over sample b's observation window. ``obs`` holds raw observations (arrays or
    tensors); experts not kept are never silent. With ``closed_width``, an expert of a modality that senses
    the grasp (``Modality.senses_grasp``: tactile) is never silent while the gripper's width in the window's
    last robot state is below it: pads that read nothing in a closed grip say the grasp is empty. With
    ``dead_camera``, one silent image key (a black camera) is enough to make an expert silent."""
    B = len(next(iter(obs.values())))
    out = torch.zeros(B, len(experts), dtype=torch.bool)
    closed = None
    if closed_width > 0 and ROBOT_STATE_KEY in obs:
        lo = ROBOT_STATE_LAYOUT["gripper_width"][0]
        closed = torch.as_tensor(obs[ROBOT_STATE_KEY])[:, -1, lo].float().lt(closed_width).cpu()
    for i, e in enumerate(experts):
        own = [k for k in e.obs_keys if k != ROBOT_STATE_KEY]
        if own and (keep is None or keep[i]):
            raw = [torch.as_tensor(obs[k]).reshape(B, -1) for k in own]  # any dtype (uint8 images)
            quiet = torch.stack([x.eq(0).all(1) if threshold <= 0 else x.float().abs().le(threshold).all(1) for x in raw])
            out[:, i] = quiet.all(0).cpu()
            cams = [j for j, k in enumerate(own) if is_image_key(k)]
            if dead_camera and cams:
                out[:, i] |= quiet[cams].any(0).cpu()
            if closed is not None and getattr(MODALITIES.get(e.cfg.modality), "senses_grasp", False):
                out[:, i] &= ~closed
    return out


def renormalize(weights: list[Tensor], keep: Sequence[bool]) -> list[Tensor]:
    """Zero the dropped experts' weights and rescale the rest to sum to one (over experts and sub-policies)."""
    w = [wi * float(k) for wi, k in zip(weights, keep)]
    total = sum(wi.sum(-1) for wi in w)
    if torch.any(total <= 0):
        raise ConsensusError("every expert with non-zero weight is missing its modality: nothing left to compose")
    return [wi / total.unsqueeze(-1) for wi in w]


class ComposedPolicy:
    """Sampling from the product of modality experts, with the queues a robot loop needs."""

    def __init__(self, experts: Sequence[ExpertFile], weights: Sequence[float] | None = None, router=None,
                 sampler: SamplerConfig = SamplerConfig("ddim", 16), n_action_steps: int | None = None,
                 device: str = "cpu", manifest_path: Path | None = None, prior: ExpertFile | None = None,
                 prior_strength: float = 1.0, gate: SilenceGate | None = None):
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
        self._stacks: dict[tuple, list] = {}  # stacked U-Nets per set of members in use (weights snapshotted)
        self.reset()

    # --- construction -------------------------------------------------------------------------------
    @classmethod
    def from_expert_file(cls, path: str | os.PathLike, device: str = "cpu", **kw) -> "ComposedPolicy":
        return cls([load_expert(path, device)], weights=[1.0], device=device, **kw)

    @classmethod
    def from_manifest(cls, path: str | os.PathLike, device: str = "cpu") -> "ComposedPolicy":
        from consensus_cli.policy.manifest import load_manifest_policy
        return load_manifest_policy(path, device)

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

    def _subpolicy_weights(self, embeddings: list[Tensor | None], keep: list[bool], k: Tensor | None, B: int,
                           silent: Tensor | None = None):
        if self.router is None:
            w = [wi.to(self.device).expand(B, -1) for wi in manual_subpolicy_weights(self.weights, self.experts)]
            w = renormalize(w, keep)
        else:
            w = self.router(embeddings, k=k, available=keep)
        return w if silent is None else gate_weights(w, silent)[0]

    # --- sampling -----------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_chunk(self, obs_history: dict[str, np.ndarray], generator: Generators = None,
                      noise: Tensor | None = None, transform: InputTransform | None = None,
                      reference: bool | None = None) -> ChunkResult:
        """Sample one action chunk from {key: (n_obs, ...)} or batched {key: (B, n_obs, ...)} history.

        ``generator``: one for the batch, or one per sample (then sample b draws what a batch of one with
        generator b draws). ``reference`` (default: the policy's ``reference`` attribute, False) runs the
        plain per-sub-policy loop instead of the stacked U-Nets; both give the same prediction up to float
        rounding."""
        chunk = self.composition(obs_history, transform, reference)
        a0 = sample(chunk.eps, (chunk.batch, self.horizon, self.action_dim), self.schedule, self.sampler,
                    generator=generator, device=self.device, noise=noise)
        actions = self.action_normalizer.unnormalize(a0).cpu().numpy()
        sub = [wi.cpu().numpy() for wi in chunk.first_weights[0]]
        per_expert = np.stack([s.sum(-1) for s in sub], -1)
        return ChunkResult(actions=actions, weights=per_expert, subpolicy_weights=sub, dropped=chunk.dropped,
                           modalities=list(self.modalities), prior_coefficients=chunk.prior_coefficients,
                           gated=chunk.gated)

    @torch.no_grad()
    def composition(self, obs_history: dict[str, np.ndarray], transform: InputTransform | None = None,
                    reference: bool | None = None) -> "Composition":
        """Encode the history once and return the composed noise predictor eps(a^k, k) of this chunk."""
        batched = self._is_batched(obs_history)
        obs = {k: (v if batched else v[None]) for k, v in obs_history.items()}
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
        fixed = None if timestep_router else self._subpolicy_weights(embeddings, keep, None, B)
        silent = None
        if self.gate is not None:  # the gate, fixed per chunk: silent experts, where an expert with weight is left
            ref = fixed if fixed is not None else self._subpolicy_weights(
                embeddings, keep, torch.zeros(B, dtype=torch.long, device=self.device), B)
            quiet = self.gate.silent(self.experts, gate_obs, keep).to(self.device)
            gated, silent = gate_weights(ref, quiet)
            fixed = gated if fixed is not None else None
        first: list = []
        in_use = torch.full((B,), float(sum(keep)), device=self.device)
        if silent is not None:
            in_use = in_use - silent.sum(-1)
        c_prior = self.prior_strength * (in_use - 1) if self.prior is not None else torch.zeros(B, device=self.device)
        prior_cond = self.prior.conditions(self.prior.normalize_obs(tens)) if bool(torch.any(c_prior > 0)) else None

        w_of = (lambda k: fixed) if fixed is not None else (
            lambda k: self._subpolicy_weights(embeddings, keep, k, B, silent))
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
                           None if silent is None else silent.cpu().numpy())

    def _reference_eps(self, conds, w_of, first: list, prior_cond, c_prior: Tensor) -> Callable[[Tensor, Tensor], Tensor]:
        """The plain loop, expert by expert and sub-policy by sub-policy: what the stacked path must equal."""

        def eps_fn(a_k: Tensor, k: Tensor) -> Tensor:
            w = w_of(k)
            if not first:
                first.append(w)
            out = torch.zeros_like(a_k)
            for e, c, wi in zip(self.experts, conds, w):
                if c is None:
                    continue
                eps_ij = e.eps_subpolicies(a_k, k, c)  # (K, B, T, A)
                out = out + torch.einsum("bk,kbta->bta", wi, eps_ij)  # sum_ij w_ij eps_ij
            if prior_cond is not None:  # (1 + c) sum_ij w_ij eps_ij - c eps_0, c per sample
                out = prior_corrected(out, self.prior.eps(a_k, k, prior_cond), c_prior.view(-1, 1, 1))
            return out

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
        scale = (1.0 + c_prior) if with_prior else None
        expert_rows = [(i, j) for (kind, i, j), _, _ in members if kind == "expert"]

        def eps_fn(a_k: Tensor, k: Tensor) -> Tensor:
            w = w_of(k)
            if not first:
                first.append(w)
            coef = torch.stack([w[i][:, j] for i, j in expert_rows])  # (M_experts, B)
            if with_prior:
                coef = torch.cat([coef * scale, (-c_prior / n_prior).expand(n_prior, -1)])
            step = int(k[0])
            eps_m = torch.cat([st(a_k, tab[step]) for (st, _), tab in zip(stacks, tables)])  # (M, B, T, A)
            return torch.einsum("mb,mbta->bta", coef.index_select(0, order), eps_m)  # sum_m coef_m eps_m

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
        """A fresh robot-loop state (history, action queue, noise generator seeded with ``seed``)."""
        return EpisodeState(deque(maxlen=self.n_obs_steps), deque(),
                            torch.Generator(device=self.device).manual_seed(int(seed)))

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
        draw alone, so E loops stepped together reproduce E loops run one after another."""
        if len(states) != len(observations):
            raise ConsensusError(f"{len(states)} episode states for {len(observations)} observations")
        need: dict[tuple, list[int]] = {}
        for n, (st, obs) in enumerate(zip(states, observations)):
            obs = {k: np.asarray(v) for k, v in obs.items()}
            if not st.obs:
                for _ in range(self.n_obs_steps - 1):
                    st.obs.append(obs)  # pad the history by repeating the first frame
            st.obs.append(obs)
            if st.actions:
                st.last_info = {**st.last_info, "new_chunk": False}
            else:
                keys = set.intersection(*(set(o) for o in st.obs)) & set(self.obs_keys)
                need.setdefault(tuple(sorted(keys)), []).append(n)
        start = self.n_obs_steps - 1
        for keys, idx in need.items():
            history = {k: np.stack([np.stack([o[k] for o in states[n].obs]) for n in idx]) for k in keys}
            res = self.predict_chunk(history, generator=[states[n].generator for n in idx])
            for b, n in enumerate(idx):
                states[n].actions.extend(res.actions[b, start:start + self.n_action_steps])
                states[n].last_info = {**res.info_of(b), "new_chunk": True}
        return [st.actions.popleft().astype(np.float32) for st in states]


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


@dataclass
class EpisodeState:
    """One robot loop's memory: the last n_obs_steps observations, the queued actions of the current chunk,
    the sampler's noise generator and the last chunk's info."""

    obs: deque
    actions: deque
    generator: torch.Generator
    last_info: dict = field(default_factory=dict)


def load_policy(path: str | os.PathLike, device: str = "cpu") -> ComposedPolicy:
    """A manifest (.json) or a single expert file (.st) as a runnable policy."""
    path = Path(path)
    if not path.exists():
        raise ConsensusError(f"policy '{path}' does not exist: compose one with `consensus compose` or pass an expert .st")
    if path.suffix == ".json":
        return ComposedPolicy.from_manifest(path, device)
    return ComposedPolicy.from_expert_file(path, device)
