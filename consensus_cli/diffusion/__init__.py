"""DDPM noise schedule and the DDPM / DDIM samplers, written from the formulas."""

from consensus_cli.diffusion.schedule import NoiseSchedule, squaredcos_cap_v2_betas
from consensus_cli.diffusion.samplers import SamplerConfig, sample, timesteps

__all__ = ["NoiseSchedule", "SamplerConfig", "sample", "squaredcos_cap_v2_betas", "timesteps"]
