"""The forward (noising) process of DDPM.

    q(a^k | a^0) = N( sqrt(abar_k) a^0, (1 - abar_k) I ),   abar_k = prod_{s<=k} (1 - beta_s)

with the squaredcos_cap_v2 betas (Nichol & Dhariwal's cosine schedule):

    abar(t) = cos^2( (t + 0.008) / 1.008 * pi / 2 ),   beta_i = min(1 - abar((i+1)/K) / abar(i/K), 0.999)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

BETA_SCHEDULES = ("squaredcos_cap_v2", "linear")


def squaredcos_cap_v2_betas(num_steps: int, max_beta: float = 0.999) -> torch.Tensor:
    def abar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    return torch.tensor(
        [min(1 - abar((i + 1) / num_steps) / abar(i / num_steps), max_beta) for i in range(num_steps)],
        dtype=torch.float64)


@dataclass(frozen=True)
class NoiseSchedule:
    """Training-time schedule; experts composed together must share it exactly."""

    num_train_steps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    prediction: str = "epsilon"
    clip_sample: bool = True
    clip_range: float = 1.0
    variance: str = "fixed_small"

    def __post_init__(self):
        if self.beta_schedule not in BETA_SCHEDULES:
            raise ValueError(f"beta_schedule must be one of {BETA_SCHEDULES}")
        if self.prediction != "epsilon" or self.variance != "fixed_small":
            raise ValueError("only epsilon prediction with fixed_small variance is implemented")

    @property
    def betas(self) -> torch.Tensor:
        if self.beta_schedule == "linear":
            return torch.linspace(1e-4, 0.02, self.num_train_steps, dtype=torch.float64)
        return squaredcos_cap_v2_betas(self.num_train_steps)

    @property
    def alphas_cumprod(self) -> torch.Tensor:
        return torch.cumprod(1.0 - self.betas, dim=0)

    def add_noise(self, a0: torch.Tensor, noise: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """a^k = sqrt(abar_k) a^0 + sqrt(1 - abar_k) eps, with k of shape (B,)."""
        abar = self.alphas_cumprod.to(a0.device, torch.float32)[k].view(-1, *([1] * (a0.dim() - 1)))
        return abar.sqrt() * a0 + (1 - abar).sqrt() * noise

    def training_draws(self, a0: torch.Tensor, generator: torch.Generator | None = None,
                       draws: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(noise, k, a^k) for a training step: `draws` noisings of every clean chunk in a0 (B, T, A),
        stacked draw after draw along the batch, so (draws * B, ...). All noises are drawn before all steps."""
        noise = torch.cat([torch.randn(a0.shape, generator=generator, device=a0.device) for _ in range(draws)])
        k = torch.cat([torch.randint(0, self.num_train_steps, (a0.shape[0],), generator=generator, device=a0.device)
                       for _ in range(draws)])
        return noise, k, self.add_noise(a0.repeat(draws, *([1] * (a0.dim() - 1))), noise, k)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "NoiseSchedule":
        return cls(**d)
