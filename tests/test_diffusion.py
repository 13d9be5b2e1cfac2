"""The noise schedule and samplers, checked against closed forms."""

import math

import pytest
import torch

from consensus_cli.diffusion import NoiseSchedule, SamplerConfig, sample


def test_squaredcos_cap_v2_betas_match_the_closed_form():
    sched = NoiseSchedule(num_train_steps=100)
    K = 100
    f = lambda t: math.cos((t / K + 0.008) / 1.008 * math.pi / 2) ** 2
    expected_betas = torch.tensor([min(1 - f(i + 1) / f(i), 0.999) for i in range(K)], dtype=torch.float64)
    assert torch.allclose(sched.betas, expected_betas, atol=1e-12)
    # abar_k = prod(1 - beta) equals f(k+1)/f(0) while no beta is capped
    expected_abar = torch.tensor([f(k + 1) / f(0) for k in range(K)], dtype=torch.float64)
    capped = expected_betas >= 0.999
    first_cap = int(capped.nonzero()[0]) if capped.any() else K
    assert torch.allclose(sched.alphas_cumprod[:first_cap], expected_abar[:first_cap], rtol=1e-9)
    assert sched.alphas_cumprod[0] > 0.999 and sched.alphas_cumprod[-1] < 1e-3


def gaussian_eps(mu: float, s: float, sched: NoiseSchedule):
    """Exact noise prediction E[eps | a^k] for a^0 ~ N(mu, s^2)."""
    abar = sched.alphas_cumprod.float()

    def eps_fn(a, k):
        ab = abar[k].view(-1, *([1] * (a.dim() - 1)))
        return (1 - ab).sqrt() * (a - ab.sqrt() * mu) / (ab * s * s + 1 - ab)

    return eps_fn


@pytest.mark.parametrize("sampler,std_tol", [(SamplerConfig("ddpm"), 0.02), (SamplerConfig("ddim", 100), 0.02),
                                             (SamplerConfig("ddim", 16), 0.035), (SamplerConfig("ddim", 16, eta=1.0), 0.06)])
def test_sampling_the_exact_noise_of_a_gaussian_reproduces_it(sampler, std_tol):
    sched = NoiseSchedule()
    mu, s = 0.3, 0.15
    g = torch.Generator().manual_seed(0)
    x = sample(gaussian_eps(mu, s, sched), (20000, 1), sched, sampler, generator=g)
    assert abs(x.mean().item() - mu) < 0.01
    # every sampler under-disperses by a discretisation error that shrinks with more steps (the ancestral
    # ddim most: std 0.104 for 0.15 at 16 steps)
    assert abs(x.std().item() - s) < std_tol


def test_ddim_with_eta_1_on_every_step_is_ddpm():
    """eta = 1 on the full schedule has DDPM's posterior mean and fixed_small variance, draw for draw."""
    sched = NoiseSchedule()
    fn = gaussian_eps(0.2, 0.4, sched)
    a = sample(fn, (64, 16, 3), sched, SamplerConfig("ddpm"), generator=torch.Generator().manual_seed(3))
    b = sample(fn, (64, 16, 3), sched, SamplerConfig("ddim", 100, eta=1.0), generator=torch.Generator().manual_seed(3))
    assert torch.allclose(a, b, atol=1e-4)
    c = sample(fn, (64, 16, 3), sched, SamplerConfig("ddim", 100, eta=0.0), generator=torch.Generator().manual_seed(3))
    assert not torch.allclose(a, c, atol=1e-2)


@pytest.mark.parametrize("eta", [-0.1, 1.5])
def test_impossible_eta_is_refused(eta):
    with pytest.raises(ValueError, match="eta"):
        SamplerConfig("ddim", 8, eta=eta)


def test_ddpm_discretisation_error_shrinks_with_more_train_steps():
    mu, s = 0.3, 0.15
    errs = []
    for K in (100, 1000):
        sched = NoiseSchedule(num_train_steps=K)
        x = sample(gaussian_eps(mu, s, sched), (20000, 1), sched, SamplerConfig("ddpm"),
                   generator=torch.Generator().manual_seed(0))
        errs.append(abs(x.std().item() - s))
    assert errs[1] < 0.005 and errs[1] < errs[0] / 3


def test_sampling_is_reproducible_for_a_seed():
    sched = NoiseSchedule()
    fn = gaussian_eps(0.0, 0.5, sched)
    a = sample(fn, (4, 16, 10), sched, SamplerConfig(), generator=torch.Generator().manual_seed(7))
    b = sample(fn, (4, 16, 10), sched, SamplerConfig(), generator=torch.Generator().manual_seed(7))
    assert torch.equal(a, b)


def test_add_noise_follows_q_sample():
    sched = NoiseSchedule()
    a0, n = torch.ones(3, 2), torch.full((3, 2), 2.0)
    k = torch.tensor([0, 50, 99])
    out = sched.add_noise(a0, n, k)
    ab = sched.alphas_cumprod.float()[k][:, None]
    assert torch.allclose(out, ab.sqrt() + 2 * (1 - ab).sqrt())
