"""The router R(e_1..e_N) -> consensus weights, computed once per chunk from the observation history.

Variants
- ``modality``  (default, the paper's equations): w = softmax(R(e)) over the N experts, and each
  expert's K_i sub-policies share w_i equally: w_ij = w_i / K_i.
- ``subpolicy`` (the paper's public code): one softmax over all sum_i K_i sub-policies, w_ij directly;
  a modality's weight is sum_j w_ij.
- ``timestep``  (the paper's future work): like ``modality`` but R also reads the diffusion step k,
  so the weights may change along the denoising chain.

Experts missing at run time are masked out of the softmax: the remaining weights renormalize.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from consensus_cli.errors import ConsensusError
from consensus_cli.networks import SinusoidalStepEmbedding
from consensus_cli.policy.checkpoint import ROUTER_VARIANTS  # noqa: F401  (the router file's schema lists them)


class Router(nn.Module):
    def __init__(self, embedding_dims: Sequence[int], num_subpolicies: Sequence[int], variant: str = "modality",
                 hidden: int = 128, step_embed_dim: int = 32):
        super().__init__()
        if variant not in ROUTER_VARIANTS:
            raise ConsensusError(f"unknown router variant '{variant}': choose one of {', '.join(ROUTER_VARIANTS)}")
        self.variant = variant
        self.embedding_dims = [int(d) for d in embedding_dims]
        self.num_subpolicies = [int(k) for k in num_subpolicies]
        self.per_step = variant == "timestep"
        n_out = sum(self.num_subpolicies) if variant == "subpolicy" else len(self.embedding_dims)
        in_dim = sum(self.embedding_dims) + (step_embed_dim if self.per_step else 0)
        # per-expert LayerNorm so no expert's embedding scale dominates the router's input
        self.norms = nn.ModuleList(nn.LayerNorm(d) for d in self.embedding_dims)
        self.step_embed = SinusoidalStepEmbedding(step_embed_dim) if self.per_step else None
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden), nn.Mish(), nn.Linear(hidden, n_out))  # 2-layer MLP
        nn.init.zeros_(self.mlp[-1].weight)  # start from equal weights
        nn.init.zeros_(self.mlp[-1].bias)

    def logits(self, embeddings: Sequence[Tensor | None], k: Tensor | None = None) -> Tensor:
        ref = next(e for e in embeddings if e is not None)
        x = [norm(e) if e is not None else ref.new_zeros(ref.shape[0], d)
             for norm, e, d in zip(self.norms, embeddings, self.embedding_dims)]
        if self.per_step:
            if k is None:
                raise ValueError("the timestep router needs the diffusion step k")
            x.append(self.step_embed(k.to(ref.device)).to(ref.dtype))
        return self.mlp(torch.cat(x, -1))

    def forward(self, embeddings: Sequence[Tensor | None], k: Tensor | None = None,
                available: Sequence[bool] | None = None) -> list[Tensor]:
        """Per-expert sub-policy weights [(B, K_1), ..., (B, K_N)] that sum to one over all (i, j)."""
        available = [e is not None for e in embeddings] if available is None else list(available)
        if not any(available):
            raise ConsensusError("no expert is available to the router")
        z = self.logits(embeddings, k)
        if self.variant == "subpolicy":
            mask = torch.tensor([a for a, K in zip(available, self.num_subpolicies) for _ in range(K)], device=z.device)
            w = torch.softmax(z.masked_fill(~mask, float("-inf")), -1)
            return list(torch.split(w, self.num_subpolicies, dim=-1))
        mask = torch.tensor(available, device=z.device)
        w = torch.softmax(z.masked_fill(~mask, float("-inf")), -1)  # (B, N) consensus weights
        return [w[:, i:i + 1].expand(-1, K) / K for i, K in enumerate(self.num_subpolicies)]

    def config(self) -> dict:
        return {"variant": self.variant, "embedding_dims": self.embedding_dims,
                "num_subpolicies": self.num_subpolicies, "hidden": self.mlp[0].out_features,
                "step_embed_dim": self.step_embed.dim if self.per_step else 32}

    @classmethod
    def from_config(cls, cfg: dict) -> "Router":
        return cls(cfg["embedding_dims"], cfg["num_subpolicies"], cfg["variant"], cfg["hidden"], cfg["step_embed_dim"])


# --- router files -----------------------------------------------------------------------------------
def save_router(path, router: Router, experts, provenance: dict | None = None) -> None:
    """Router weights plus the SHA-256 of every expert file it was trained for."""
    from consensus_cli.policy.checkpoint import ROUTER_KIND, save_tensors

    meta = {"variant": router.variant, "router_config": router.config(),
            "experts": [{"sha256": ef.sha256, "modality": ef.modality, "path": ef.path.name,
                         "num_subpolicies": len(ef.expert.subpolicies)} for ef in experts],
            "provenance": provenance or {}}
    save_tensors(path, router.state_dict(), ROUTER_KIND, meta)


def load_router(path, experts, device: str = "cpu") -> tuple[Router, dict]:
    """Load a router and check it was trained for exactly these expert files, in this order."""
    from consensus_cli.policy.checkpoint import ROUTER_KIND, load_tensors

    tensors, meta = load_tensors(path, ROUTER_KIND, "router file")
    trained_for = meta.get("experts", [])
    if len(trained_for) != len(experts):
        raise ConsensusError(f"router '{path}' was trained for {len(trained_for)} experts, not {len(experts)}; "
                             "train a router for these experts (`consensus compose ... --router learned`)")
    for i, (want, ef) in enumerate(zip(trained_for, experts)):
        if want.get("sha256") != ef.sha256:
            raise ConsensusError(f"router '{path}' was trained for expert {i} = {want.get('path')} "
                                 f"(sha256 {want.get('sha256', '')[:12]}…), but '{ef.path}' has sha256 {ef.sha256[:12]}…; "
                                 "retrain the router for these experts")
    with torch.device("meta"):  # the router the metadata describes, without memory: compared with the tensors first
        want = {k: tuple(v.shape) for k, v in Router.from_config(meta["router_config"]).state_dict().items()}
    have = {k: tuple(v.shape) for k, v in tensors.items()}
    if want != have:
        bad = sorted(set(want) ^ set(have)) or [k for k in want if want[k] != have[k]]
        raise ConsensusError(f"router file '{path}' is inconsistent (tensor {bad[0]} does not fit its router_config); "
                             "retrain it")
    for k, v in tensors.items():
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise ConsensusError(f"router file '{path}': tensor {k} holds non-finite values (NaN or Inf); retrain it")
    router = Router.from_config(meta["router_config"])
    router.load_state_dict(tensors)
    return router.to(device).eval(), meta
