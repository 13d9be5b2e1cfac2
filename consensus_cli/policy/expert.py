"""A modality expert: K sub-policies, each a diffusion noise predictor eps_ij(a^k, e_ij, k) on its own
view of the modality (robot state joins every view), and the intra-modality composition

    eps_i(a^k, m_i, k) = (1 / K_i) sum_j eps_ij(a^k, m_i, k)

The normalization stats live inside the expert (buffers), so one file is a complete policy.
The fusion baselines are experts too: `concat` conditions one policy on the concatenated embeddings of
several modalities; `moe` gates the modality features softly and conditions on their weighted sum.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from consensus_cli.data.keys import ROBOT_STATE_KEY
from consensus_cli.data.normalize import MinMaxNormalizer
from consensus_cli.diffusion import NoiseSchedule
from consensus_cli.errors import ConsensusError
from consensus_cli.networks import ConditionalUnet1D, MLPEncoder
from consensus_cli.policy.config import ExpertConfig
from consensus_cli.policy.modalities import get_modality, modality_of_key, view_context

ACTIONS = "actions"


class SubPolicy(nn.Module):
    """eps_ij: per-key view encoders + robot-state MLP -> conditioning e_ij -> FiLM temporal U-Net."""

    def __init__(self, cfg: ExpertConfig, obs_shapes: dict[str, tuple], j: int):
        super().__init__()
        self.cfg = cfg
        self.keys = list(cfg.obs_keys)
        self.views = {}
        self.encoders = nn.ModuleDict()
        for key in self.keys:
            mod = get_modality(modality_of_key(key))
            self.views[key] = mod.view(j, cfg.views, cfg.num_subpolicies, cfg.view_rule)
            self.encoders[key] = mod.build_encoder(tuple(obs_shapes[key]), self.views[key], cfg)
        state_index = cfg.state_index(obs_shapes[ROBOT_STATE_KEY][-1])
        self.register_buffer("state_index", torch.tensor(state_index, dtype=torch.long), persistent=False)
        self.state_encoder = MLPEncoder(len(state_index), (2 * cfg.state_embed_dim,), cfg.state_embed_dim)
        self.groups = {m: [k for k in self.keys if modality_of_key(k) == m] for m in cfg.modalities}
        if cfg.fusion == "moe":
            self.projections = nn.ModuleDict({m: nn.Linear(len(ks) * cfg.embed_dim, cfg.embed_dim)
                                              for m, ks in self.groups.items()})
            self.gate = nn.Sequential(nn.Linear(len(self.groups) * cfg.embed_dim, cfg.embed_dim), nn.Mish(),
                                      nn.Linear(cfg.embed_dim, len(self.groups)))
            feat_dim = cfg.embed_dim
        else:
            feat_dim = len(self.keys) * cfg.embed_dim
        self.cond_dim = cfg.n_obs_steps * (feat_dim + cfg.state_embed_dim)
        self.noise_pred = ConditionalUnet1D(cfg.action_dim, self.cond_dim, cfg.down_dims, cfg.kernel_size,
                                            cfg.n_groups, cfg.step_embed_dim)
        self.last_gate: Tensor | None = None

    def embed(self, nobs: dict[str, Tensor], ctx: dict[str, Tensor]) -> Tensor:
        """e_ij from the normalized observation history: (B, n_obs, ...) -> (B, cond_dim)."""
        B, n = nobs[ROBOT_STATE_KEY].shape[:2]
        feats = {k: self.encoders[k](nobs[k].flatten(0, 1), ctx) for k in self.keys}  # (B*n, D) each
        if self.cfg.fusion == "moe":
            f = torch.stack([self.projections[m](torch.cat([feats[k] for k in ks], -1))
                             for m, ks in self.groups.items()], 1)  # (B*n, M, D)
            g = F.softmax(self.gate(f.flatten(1)), dim=-1)  # soft gate over modality features
            self.last_gate = g.view(B, n, -1).mean(1).detach()
            fused = (g.unsqueeze(-1) * f).sum(1)
        else:
            fused = torch.cat([feats[k] for k in self.keys], -1) if self.keys else nobs[ROBOT_STATE_KEY].new_zeros(B * n, 0)
        state = self.state_encoder(nobs[ROBOT_STATE_KEY].flatten(0, 1).index_select(-1, self.state_index))
        return torch.cat([fused, state], -1).view(B, -1)

    def forward(self, a_k: Tensor, k: Tensor, cond: Tensor) -> Tensor:
        return self.noise_pred(a_k, k, cond)


class ModalityExpert(nn.Module):
    """Expert i: normalizers, K sub-policies and the averaged noise prediction eps_i."""

    def __init__(self, cfg: ExpertConfig, obs_shapes: dict[str, tuple], stats: dict[str, dict] | None,
                 schedule: NoiseSchedule):
        super().__init__()
        self.cfg, self.schedule = cfg, schedule
        self.obs_keys = list(cfg.obs_keys) + [ROBOT_STATE_KEY]
        missing = [k for k in self.obs_keys if k not in obs_shapes]
        if missing:
            raise ConsensusError(f"expert '{cfg.modality}' needs observations {missing} that the data does not have")
        self.obs_shapes = {k: tuple(obs_shapes[k]) for k in self.obs_keys}
        self.normalizers = nn.ModuleDict()
        for key in [ACTIONS, ROBOT_STATE_KEY] + [k for k in cfg.obs_keys if get_modality(modality_of_key(k)).uses_stats]:
            dim = cfg.action_dim if key == ACTIONS else self.obs_shapes[key][-1]
            if stats is not None and key not in stats:
                raise ConsensusError(f"the dataset has no normalization stats for '{key}'; re-collect or rewrite it")
            self.normalizers[key] = MinMaxNormalizer(stats[key] if stats is not None else dim)
        self.subpolicies = nn.ModuleList(SubPolicy(cfg, self.obs_shapes, j) for j in range(cfg.num_subpolicies))

    # --- observations -------------------------------------------------------------------------------
    def normalize_obs(self, obs: dict[str, Tensor]) -> dict[str, Tensor]:
        """Raw history {key: (B, n_obs, ...)} -> normalized model inputs (the space importance perturbs)."""
        out = {}
        for key in self.obs_keys:
            if key not in obs:
                raise ConsensusError(f"observation '{key}' is missing; expert '{self.cfg.modality}' reads {self.obs_keys}")
            x = obs[key]
            want = self.obs_shapes[key]
            if tuple(x.shape[2:]) != want:
                raise ConsensusError(f"observation '{key}' has shape {tuple(x.shape[2:])} per step, expected {want}")
            if key == ROBOT_STATE_KEY:
                out[key] = self.normalizers[key].normalize(x.float())
            else:
                mod = get_modality(modality_of_key(key))
                out[key] = mod.normalize(x, self.normalizers[key] if key in self.normalizers else None)
        return out

    def unnormalize_input(self, key: str, x: Tensor) -> Tensor:
        """A normalized model input of ``key`` (B, n_obs, ...) back in raw units (float)."""
        mod = get_modality(modality_of_key(key))
        return mod.unnormalize(x, self.normalizers[key] if key in self.normalizers else None)

    def conditions(self, nobs: dict[str, Tensor]) -> list[Tensor]:
        """[e_i1, ..., e_iK]: each sub-policy's conditioning on its own view."""
        ctx = view_context(nobs, self.normalizers)
        return [sp.embed(nobs, ctx) for sp in self.subpolicies]

    @staticmethod
    def embedding(conds: list[Tensor]) -> Tensor:
        """e_i, the expert's embedding the router reads: its sub-policies' conditionings side by side."""
        return torch.cat(conds, -1)

    @property
    def embedding_dim(self) -> int:
        return sum(sp.cond_dim for sp in self.subpolicies)

    # --- noise prediction ---------------------------------------------------------------------------
    def eps_subpolicies(self, a_k: Tensor, k: Tensor, conds: list[Tensor]) -> Tensor:
        """(K, B, T, A): every sub-policy's noise prediction."""
        return torch.stack([sp(a_k, k, c) for sp, c in zip(self.subpolicies, conds)])

    def eps(self, a_k: Tensor, k: Tensor, conds: list[Tensor]) -> Tensor:
        """eps_i = (1/K) sum_j eps_ij."""
        return self.eps_subpolicies(a_k, k, conds).mean(0)

    # --- training -----------------------------------------------------------------------------------
    def normalize_actions(self, actions: Tensor) -> Tensor:
        return self.normalizers[ACTIONS].normalize(actions)

    def unnormalize_actions(self, actions: Tensor) -> Tensor:
        return self.normalizers[ACTIONS].unnormalize(actions)

    def loss(self, obs: dict[str, Tensor], actions: Tensor, generator: torch.Generator | None = None,
             draws: int = 1) -> tuple[Tensor, Tensor]:
        """Each sub-policy's own noise-prediction loss MSE(eps_ij(a^k, k), eps); returns (sum, per-sub-policy).

        With draws > 1 every window is noised `draws` times (own noise, own step k) and the observation is
        encoded once: the denoiser sees more (noise, k) pairs per step for little more than the cost of
        the U-Net, since the encoders dominate a step on images. draws = 1 is the plain estimator.
        """
        noise, k, a_k = self.schedule.training_draws(self.normalize_actions(actions), generator, draws)
        conds = self.conditions(self.normalize_obs(obs))
        per = torch.stack([F.mse_loss(sp(a_k, k, c.repeat(draws, 1)), noise) for sp, c in zip(self.subpolicies, conds)])
        return per.sum(), per.detach()


def to_tensors(batch_obs: dict[str, np.ndarray], device: str | torch.device = "cpu") -> dict[str, Tensor]:
    """Numpy history (images stay uint8 until the expert converts them) -> torch tensors."""
    return {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in batch_obs.items()}

