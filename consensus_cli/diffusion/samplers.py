"""Reverse-process samplers driven by any noise predictor eps(a^k, k).

DDPM (Ho et al.), fixed_small variance:
    a0_hat = (a^k - sqrt(1 - abar_k) eps) / sqrt(abar_k)                      (clipped to [-1, 1])
    mean   = sqrt(abar_{k-1}) beta_k / (1 - abar_k) a0_hat + sqrt(alpha_k) (1 - abar_{k-1}) / (1 - abar_k) a^k
    a^{k-1} = mean + sqrt(beta_k (1 - abar_{k-1}) / (1 - abar_k)) z,  z ~ N(0, I),  no noise at k = 0
DDIM (Song et al.) on S evenly spaced steps k_s = s * (K // S), with stochasticity eta in [0, 1]:
    sigma    = eta sqrt((1 - abar_prev) / (1 - abar_k)) sqrt(1 - abar_k / abar_prev)
    a^{prev} = sqrt(abar_prev) a0_hat + sqrt(1 - abar_prev - sigma^2) eps_hat + sigma z,   abar_prev = 1 after the last step
eta = 0 is the deterministic sampler; eta = 1 is ancestral (DDPM-like) sampling on the S-step sub-sequence
(on the full schedule it is DDPM draw for draw). With few steps the ancestral sampler under-disperses:
for an exact Gaussian N(0.3, 0.15^2) it gives std 0.081 at 8 steps and 0.104 at 16, against 0.122 for
eta = 0 at 16 and 0.137 for DDPM-100. On the CPU-trained marker experts that concentration brings the
sampled chunks closer to the demonstrations: tactile expert (3500 steps), 8 steps, mean position error of
the executed actions 2.2 cm with eta = 1 against 3.1 cm with eta = 0 and 2.4 cm with DDPM-100
(`consensus offline-eval tactile.st --data demos.h5 --sampler ddim --sampler-steps 8 --eta 1`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable, Sequence, Union

import torch

from consensus_cli.diffusion.schedule import NoiseSchedule

SAMPLERS = ("ddpm", "ddim")
NoisePredictor = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
# one generator for the whole batch, or one per sample (sample b then draws exactly what a batch of one would
# draw from its own generator: lockstep evaluation of E episodes reproduces E one-at-a-time episodes)
Generators = Union[torch.Generator, Sequence[torch.Generator], None]


@dataclass(frozen=True)
class SamplerConfig:
    kind: str = "ddpm"
    steps: int = 100  # ddpm always runs the schedule's num_train_steps
    eta: float = 0.0  # ddim only: 0 deterministic, 1 ancestral

    def __post_init__(self):
        if self.kind not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got '{self.kind}'")
        if self.steps < 1:
            raise ValueError(f"sampler steps must be >= 1, got {self.steps}")
        if not 0.0 <= self.eta <= 1.0:
            raise ValueError(f"sampler eta must be in [0, 1] (0: deterministic ddim, 1: ancestral), got {self.eta}")

    def to_dict(self) -> dict:
        return asdict(self)


def randn(shape: tuple[int, ...], generator: Generators, device: str | torch.device = "cpu") -> torch.Tensor:
    """N(0, I) of ``shape``; with a list of generators, row b is drawn from generator b alone."""
    if generator is None or isinstance(generator, torch.Generator):
        return torch.randn(shape, generator=generator, device=device)
    if len(generator) != shape[0]:
        raise ValueError(f"{len(generator)} generators for a batch of {shape[0]}: give one per sample")
    return torch.stack([torch.randn(shape[1:], generator=g, device=device) for g in generator])


def ddim_timesteps(num_train_steps: int, steps: int) -> list[int]:
    steps = min(steps, num_train_steps)
    ratio = num_train_steps // steps
    return [s * ratio for s in range(steps)][::-1]


def timesteps(schedule: NoiseSchedule, sampler: SamplerConfig) -> list[int]:
    """The diffusion steps k at which `sample` calls the noise predictor, in the order it calls them."""
    if sampler.kind == "ddpm":
        return list(range(schedule.num_train_steps - 1, -1, -1))
    return ddim_timesteps(schedule.num_train_steps, sampler.steps)


def _a0_hat(sched: NoiseSchedule, a_k, eps, abar_k):
    a0 = (a_k - (1 - abar_k).sqrt() * eps) / abar_k.sqrt()
    if sched.clip_sample:
        a0 = a0.clamp(-sched.clip_range, sched.clip_range)
    return a0


@torch.no_grad()
def sample(eps_fn: NoisePredictor, shape: tuple[int, ...], schedule: NoiseSchedule, sampler: SamplerConfig,
           generator: Generators = None, device: str | torch.device = "cpu",
           noise: torch.Tensor | None = None) -> torch.Tensor:
    """Draw a^0 by running the reverse process from a^K ~ N(0, I) (or the given `noise`)."""
    a = randn(shape, generator, device) if noise is None else noise.to(device).clone()
    abar = schedule.alphas_cumprod.to(device, torch.float32)
    betas = schedule.betas.to(device, torch.float32)
    B = shape[0]
    if sampler.kind == "ddpm":
        for k in timesteps(schedule, sampler):
            eps = eps_fn(a, torch.full((B,), k, device=device, dtype=torch.long))
            ab_k = abar[k]
            ab_prev = abar[k - 1] if k > 0 else torch.ones((), device=device)
            a0 = _a0_hat(schedule, a, eps, ab_k)
            mean = (ab_prev.sqrt() * betas[k] / (1 - ab_k)) * a0 + ((1 - betas[k]).sqrt() * (1 - ab_prev) / (1 - ab_k)) * a
            if k > 0:
                var = (betas[k] * (1 - ab_prev) / (1 - ab_k)).clamp_min(1e-20)
                z = randn(shape, generator, device)
                a = mean + var.sqrt() * z
            else:
                a = mean
        return a
    ts = timesteps(schedule, sampler)
    ratio = schedule.num_train_steps // len(ts)
    for k in ts:
        eps = eps_fn(a, torch.full((B,), k, device=device, dtype=torch.long))
        ab_k = abar[k]
        prev = k - ratio
        ab_prev = abar[prev] if prev >= 0 else torch.ones((), device=device)
        a0 = _a0_hat(schedule, a, eps, ab_k)
        eps_hat = (a - ab_k.sqrt() * a0) / (1 - ab_k).sqrt()  # consistent with the clipped a0_hat
        if sampler.eta > 0 and prev >= 0:
            sigma = sampler.eta * ((1 - ab_prev) / (1 - ab_k)).sqrt() * (1 - ab_k / ab_prev).sqrt()
            z = randn(shape, generator, device)
            a = ab_prev.sqrt() * a0 + (1 - ab_prev - sigma ** 2).clamp_min(0).sqrt() * eps_hat + sigma * z
        else:
            a = ab_prev.sqrt() * a0 + (1 - ab_prev).sqrt() * eps_hat
    return a
