"""The learned router puts weight on the modality that is informative in each regime; joint training
and router files behave."""

import numpy as np
import pytest
import torch

from conftest import latent_batch
from consensus_cli.data.synthetic import SyntheticConfig, write_synthetic
from consensus_cli.errors import ConsensusError
from consensus_cli.policy.composed import load_policy
from consensus_cli.policy.expert_file import load_expert
from consensus_cli.policy.router import Router, load_router
from consensus_cli.training.train_composed import train_router
from consensus_cli.training.train_expert import train_expert
from consensus_cli.training.trainer import TrainConfig


@pytest.fixture(scope="module")
def regime_setup(tmp_path_factory):
    """features_a is informative when robot_state[0] < 0 (regime 0), features_b when it is > 0."""
    d = tmp_path_factory.mktemp("regime")
    data = d / "regime.h5"
    write_synthetic(data, SyntheticConfig(sources={"features_a": "a", "features_b": "b"}, mode="regime",
                                          n_demos=48, length=32), seed=1)
    paths = []
    for name in ("a", "b"):
        p = d / f"{name}.st"
        train_expert(data, "features", p, size="tiny", obs_keys=[f"features_{name}"], num_subpolicies=1,
                     train_cfg=TrainConfig(steps=300, batch_size=32, lr=2e-3, seed=0), show_progress=False)
        paths.append(p)
    router_path = d / "router.st"
    experts, router, result = train_router(paths, data, router_path, train_cfg=TrainConfig(steps=200, batch_size=32, lr=3e-3),
                                           show_progress=False)
    return data, paths, router_path, experts, router


def test_learned_router_weights_the_informative_modality_in_each_regime(regime_setup):
    data, paths, router_path, experts, router = regime_setup
    from consensus_cli.policy.composed import ComposedPolicy
    policy = ComposedPolicy(experts, router=router)
    b = latent_batch(data, 96, seed=3)
    res = policy.predict_chunk(b["obs"], generator=torch.Generator().manual_seed(0))
    regime1 = b["obs"]["robot_state"][:, -1, 0] > 0
    w_a = res.weights[:, 0]
    assert w_a[~regime1].mean() > 0.6, w_a[~regime1].mean()  # regime 0: A informative
    assert w_a[regime1].mean() < 0.4, w_a[regime1].mean()  # regime 1: B informative
    np.testing.assert_allclose(res.weights.sum(1), 1.0, atol=1e-5)


def test_router_file_binds_only_the_experts_it_was_trained_for(regime_setup, split_data, trained_split_experts):
    data, paths, router_path, experts, _ = regime_setup
    router, meta = load_router(router_path, experts)
    assert meta["variant"] == "modality" and [e["sha256"] for e in meta["experts"]] == [e.sha256 for e in experts]
    with pytest.raises(ConsensusError, match="was trained for expert 0"):
        load_router(router_path, [load_expert(trained_split_experts["a"][0]), experts[1]])
    with pytest.raises(ConsensusError, match="trained for 2 experts, not 1"):
        load_router(router_path, experts[:1])


@pytest.mark.parametrize("variant", ["modality", "subpolicy", "timestep"])
def test_router_variants_give_weights_that_sum_to_one_and_renormalize(variant):
    r = Router([6, 4], [2, 3], variant)
    with torch.no_grad():
        r.mlp[-1].weight.normal_()
    e = [torch.randn(5, 6), torch.randn(5, 4)]
    k = torch.full((5,), 10)
    w = r(e, k=k)
    assert [wi.shape for wi in w] == [(5, 2), (5, 3)]
    torch.testing.assert_close(sum(wi.sum(-1) for wi in w), torch.ones(5))
    if variant != "subpolicy":  # sub-policies of a modality share its weight equally
        torch.testing.assert_close(w[0][:, 0], w[0][:, 1])
    dropped = r([e[0], None], k=k, available=[True, False])
    torch.testing.assert_close(dropped[0].sum(-1), torch.ones(5))
    assert torch.all(dropped[1] == 0)
    if variant == "timestep":
        assert not torch.allclose(r(e, k=torch.full((5,), 90))[0], w[0])


def test_joint_training_writes_recomposable_experts_router_and_manifest(split_data, tmp_path):
    from typer.testing import CliRunner
    from consensus_cli.cli.app import app

    run = tmp_path / "run"
    res = CliRunner().invoke(app, ["train", "--modalities", "features:features_a,features:features_b", "--data",
                                   str(split_data), "--out-dir", str(run), "--size", "tiny", "-K", "1",
                                   "--steps", "20", "--batch-size", "16", "--quiet"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in run.iterdir() if not p.name.endswith(".state")) == \
        ["features_a.st", "features_b.st", "policy.json", "policy.router.st"]
    policy = load_policy(run / "policy.json")
    assert policy.router is not None and len(policy.experts) == 2
    res = CliRunner().invoke(app, ["compose", str(run / "features_a.st"), str(run / "features_b.st"), "--weights", "1,3",
                                   "--out", str(tmp_path / "manual.json")])
    assert res.exit_code == 0 and "normalized to sum to one: 0.25, 0.75" in res.output
    res = CliRunner().invoke(app, ["compose", str(run / "features_a.st"), str(run / "features_b.st"), "--router",
                                   str(run / "policy.router.st"), "--out", str(tmp_path / "bound.json")])
    assert res.exit_code == 0, res.output
