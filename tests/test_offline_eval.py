"""offline-eval: the action error of sampled chunks against held-out demonstrations."""

import pytest
from typer.testing import CliRunner

from consensus_cli.cli.app import app
from consensus_cli.diffusion import SamplerConfig
from consensus_cli.errors import ConsensusError
from consensus_cli.evaluation.offline import offline_action_error
from consensus_cli.training.train_expert import train_expert
from consensus_cli.training.trainer import TrainConfig


def test_a_trained_expert_is_closer_to_the_demos_than_an_untrained_one(split_data, trained_split_experts, tmp_path):
    trained = trained_split_experts["a"][0]
    untrained = tmp_path / "untrained.st"
    train_expert(split_data, "features", untrained, size="tiny", obs_keys=["features_a"], num_subpolicies=1,
                 train_cfg=TrainConfig(steps=1, batch_size=4), show_progress=False)
    smp = SamplerConfig("ddim", 8, eta=1.0)
    good = offline_action_error(trained, split_data, windows=32, sampler=smp)
    bad = offline_action_error(untrained, split_data, windows=32, sampler=smp)
    assert good["windows"] == bad["windows"] == 32
    assert good["position_error_m"]["mean"] < 0.85 * bad["position_error_m"]["mean"]
    again = offline_action_error(trained, split_data, windows=32, sampler=smp)
    assert again["position_error_m"] == good["position_error_m"]  # seeded windows and sampler noise


def test_offline_eval_cli_and_bad_split(split_data, trained_split_experts, tmp_path):
    path = trained_split_experts["b"][0]
    res = CliRunner().invoke(app, ["offline-eval", str(path), "--data", str(split_data), "--windows", "8",
                                   "--sampler", "ddim", "--eta", "1", "--out", str(tmp_path / "e.json")])
    assert res.exit_code == 0, res.output
    assert "position error mean" in res.output and (tmp_path / "e.json").is_file()
    with pytest.raises(ConsensusError, match="test"):
        offline_action_error(path, split_data, split="test")
