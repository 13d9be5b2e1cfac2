"""The stacked sampling path (all sub-policies of all experts as one U-Net per architecture, FiLM hoisted out of
the denoising loop) computes the same composition as the plain per-sub-policy loop it replaces."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from consensus_cli.diffusion import NoiseSchedule, SamplerConfig
from consensus_cli.networks import ConditionalUnet1D
from consensus_cli.networks.stacked import StackedUnet1D
from consensus_cli.policy.composed import ComposedPolicy, SilenceGate
from consensus_cli.policy.config import ExpertConfig
from consensus_cli.policy.expert import ModalityExpert
from consensus_cli.policy.expert_file import ExpertFile
from consensus_cli.policy.router import Router

SHAPES = {"rgb_left": (24, 32, 3), "rgb_right": (24, 32, 3), "tactile_left": (12, 32), "tactile_right": (12, 32),
          "robot_state": (16,)}


def _randomize(module: torch.nn.Module, seed: int, std: float = 0.2) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=g) * std)


@pytest.mark.parametrize("down_dims", [(16, 32), (16, 32, 64)])
def test_stacked_unets_equal_each_unet_alone(down_dims):
    torch.manual_seed(0)
    unets = [ConditionalUnet1D(10, cond, down_dims, n_groups=4).eval() for cond in (24, 24, 40)]  # widths may differ
    for i, u in enumerate(unets):
        _randomize(u, i)
    stacked = StackedUnet1D(unets)
    B, steps = 3, [99, 42, 0]
    conds = [torch.randn(B, u.cond_dim) for u in unets]
    a = torch.randn(B, 16, 10)
    tables = stacked.film_tables(steps, conds)
    for k in steps:
        with torch.no_grad():
            want = torch.stack([u(a, torch.full((B,), k), c) for u, c in zip(unets, conds)])
        torch.testing.assert_close(stacked(a, tables[k]), want, rtol=1e-5, atol=1e-5)


def test_stacking_refuses_unets_of_different_architectures():
    with pytest.raises(ValueError, match="one architecture"):
        StackedUnet1D([ConditionalUnet1D(10, 8, (16, 32)), ConditionalUnet1D(10, 8, (16, 32, 64))])


def _stats(dim: int) -> dict:
    return {"min": -np.ones(dim, np.float32), "max": np.ones(dim, np.float32),
            "mean": np.zeros(dim, np.float32), "std": np.ones(dim, np.float32)}


def _expert(modality: str, keys: list[str], seed: int, K: int = 2, **cfg) -> ExpertFile:
    config = ExpertConfig.with_size("tiny", modality=modality, obs_keys=keys, num_subpolicies=K, **cfg)
    stats = {"actions": _stats(10), "robot_state": _stats(16), **{k: _stats(SHAPES[k][-1]) for k in keys}}
    torch.manual_seed(seed)
    expert = ModalityExpert(config, SHAPES, stats, NoiseSchedule())
    _randomize(expert, seed)
    return ExpertFile(expert=expert.eval(), path=Path(f"{modality}{seed}.st"), sha256=str(seed))


@pytest.fixture(scope="module")
def experts():
    rgb = _expert("rgb", ["rgb_left", "rgb_right"], 1)
    tac = _expert("tactile", ["tactile_left", "tactile_right"], 2)
    narrow = _expert("tactile", ["tactile_left"], 3, K=1, down_dims=(16, 32, 64))  # another architecture
    prior = _expert("state", [], 4, K=1)
    return {"rgb": rgb, "tactile": tac, "narrow": narrow, "prior": prior}


def _history(B: int, seed: int = 0, silent_tactile: int | None = None) -> dict:
    rng = np.random.default_rng(seed)
    h = {k: (rng.integers(0, 256, (B, 2, *s), dtype=np.uint8) if k.startswith("rgb") else
             rng.random((B, 2, *s), dtype=np.float32)) for k, s in SHAPES.items()}
    if silent_tactile is not None:  # one sample's pads read nothing: the gate leaves the tactile expert out
        for k in ("tactile_left", "tactile_right"):
            h[k][silent_tactile] = 0.0
    return h


def _policy(experts, weights: str, gate: bool, prior: bool, sampler=SamplerConfig("ddim", 4, eta=1.0)):
    files = [experts["rgb"], experts["tactile"], experts["narrow"]]
    kw = dict(sampler=sampler, gate=SilenceGate() if gate else None,
              prior=experts["prior"] if prior else None, prior_strength=0.5)
    if weights == "manual":
        return ComposedPolicy(files, weights=[0.5, 0.3, 0.2], **kw)
    router = Router([f.expert.embedding_dim for f in files], [len(f.expert.subpolicies) for f in files], weights)
    _randomize(router, 7, std=0.05)
    return ComposedPolicy(files, router=router.eval(), **kw)


@pytest.mark.parametrize("weights", ["manual", "modality", "subpolicy", "timestep"])
@pytest.mark.parametrize("gate,prior", [(False, False), (True, False), (False, True), (True, True)])
def test_stacked_and_reference_compositions_give_the_same_noise_and_actions(experts, weights, gate, prior):
    policy = _policy(experts, weights, gate, prior)
    h = _history(3, silent_tactile=1)
    fast, ref = policy.composition(h), policy.composition(h, reference=True)
    a = torch.randn(3, 16, 10, generator=torch.Generator().manual_seed(0))
    for k in (75, 50, 0):
        kk = torch.full((3,), k)
        torch.testing.assert_close(fast.eps(a, kk), ref.eps(a, kk), rtol=1e-4, atol=1e-5)
    if gate:
        assert fast.gated.tolist() == ref.gated.tolist() and fast.gated[1].tolist() == [False, True, True]
    x = policy.predict_chunk(h, generator=torch.Generator().manual_seed(5))
    y = policy.predict_chunk(h, generator=torch.Generator().manual_seed(5), reference=True)
    np.testing.assert_allclose(x.actions, y.actions, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(x.weights, y.weights, rtol=1e-6, atol=1e-7)
    assert x.info_of(1) == y.info_of(1)


def test_one_generator_per_sample_draws_what_each_sample_draws_alone(experts):
    policy = _policy(experts, "manual", gate=False, prior=False)
    h = _history(3, seed=1)
    batch = policy.predict_chunk(h, generator=[torch.Generator().manual_seed(s) for s in (10, 11, 12)])
    for b, s in enumerate((10, 11, 12)):
        alone = policy.predict_chunk({k: v[b] for k, v in h.items()}, generator=torch.Generator().manual_seed(s))
        np.testing.assert_allclose(batch.actions[b], alone.actions[0], rtol=1e-5, atol=1e-5)


def test_act_many_steps_several_loops_as_if_each_ran_alone(experts):
    policy = _policy(experts, "modality", gate=True, prior=True, sampler=SamplerConfig("ddim", 2, eta=1.0))
    h = _history(2, seed=3, silent_tactile=0)
    frames = [[{k: v[b, t] for k, v in h.items()} for t in (0, 1)] * 5 for b in range(2)]  # 10 steps each
    states = [policy.new_episode(seed) for seed in (0, 1)]
    together = [policy.act_many(states, [frames[0][t], frames[1][t]]) for t in range(10)]
    for b, seed in enumerate((0, 1)):
        policy.reset(seed)
        alone = [policy.act(frames[b][t]) for t in range(10)]
        np.testing.assert_allclose(np.stack([s[b] for s in together]), np.stack(alone), rtol=1e-5, atol=1e-5)
    assert states[0].last_info["gated"] == ["tactile", "tactile"] and "gated" in states[1].last_info
