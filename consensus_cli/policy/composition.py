"""The consensus score: at every denoising step k

    eps(a^k, s, k) = sum_i w_i(s) eps_i(a^k, m_i, k),   eps_i = (1/K_i) sum_j eps_ij

or, with a sub-policy router, sum_ij w_ij eps_ij: the ONE place where the weights, their renormalization,
the prior correction and the weighted sum are computed, for sampling (policy/composed.py) and for the
composed training loss (training/train_composed.py). The weights w come from a manifest: manual values
(w_ij = w_i / K_i) or a learned router (policy/router.py). Experts missing at run time are dropped and the
rest renormalized; the silence gate (policy/gate.py) drops silent experts the same way, per sample.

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

Every composition is then a weighted sum over members m (the experts' sub-policies, and the prior's):

    eps = sum_m coef_m eps_m,   coef_ij = (1 + c) w_ij,   coef_0j = -c / K_0    (c = 0 without a prior)
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from consensus_cli.errors import ConsensusError


def manual_subpolicy_weights(w: Sequence[float], experts: Sequence) -> list[Tensor]:
    """Manual w_i spread evenly over the expert's sub-policies: w_ij = w_i / K_i."""
    return [torch.full((len(e.subpolicies),), float(wi) / len(e.subpolicies)) for wi, e in zip(w, experts)]


def renormalize(weights: list[Tensor], keep: Sequence[bool]) -> list[Tensor]:
    """Zero the dropped experts' weights and rescale the rest to sum to one (over experts and sub-policies)."""
    w = [wi * float(k) for wi, k in zip(weights, keep)]
    total = sum(wi.sum(-1) for wi in w)
    if torch.any(total <= 0):
        raise ConsensusError("every expert with non-zero weight is missing its modality: nothing left to compose")
    return [wi / total.unsqueeze(-1) for wi in w]


def check_prior(prior, strength: float) -> None:
    """Refuse a prior that is not a state expert, or a strength outside [0, 1]."""
    if not 0.0 <= float(strength) <= 1.0:
        raise ConsensusError(f"prior strength must be in [0, 1], got {strength}")
    if prior is not None and prior.expert.cfg.obs_keys:
        raise ConsensusError(f"the prior '{prior.path}' is a {prior.modality} expert reading {prior.expert.cfg.obs_keys}: "
                             "a prior must be a state expert (`consensus train-expert --modality state`)")


def prior_corrected(eps: Tensor, eps_prior: Tensor, c: float | Tensor) -> Tensor:
    """(1 + c) sum_i w_i eps_i - c eps_0, with c = strength x (N - 1): see the module docstring."""
    return (1.0 + c) * eps - c * eps_prior


def prior_coefficient(strength: float, in_use: Tensor) -> Tensor:
    """c = strength x (N - 1), per sample, N the experts in use (neither dropped nor gated)."""
    return float(strength) * (in_use - 1)


def member_coefficients(weights: Sequence[Tensor], c: Tensor | None = None, n_prior: int = 0) -> Tensor:
    """(M, B): coef_ij = (1 + c) w_ij for every expert's sub-policies (expert by expert), then -c / K_0 for
    each of the prior's K_0 = ``n_prior`` sub-policies; ``c`` (B,) or None for the plain sum."""
    coef = torch.cat([wi.transpose(0, 1) for wi in weights])  # (sum_i K_i, B)
    if c is None or n_prior == 0:
        return coef
    return torch.cat([coef * (1.0 + c), (-c / n_prior).expand(n_prior, -1)])


def composed_noise(eps_m: Tensor, coef: Tensor) -> Tensor:
    """eps = sum_m coef_m eps_m: members' predictions (M, B, T, A) and coefficients (M, B) -> (B, T, A)."""
    return torch.einsum("mb,mbta->bta", coef, eps_m)
