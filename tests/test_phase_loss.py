"""`consensus phase-loss`: the experts' losses, the composed loss and the weights before and after first touch."""

from __future__ import annotations

import h5py
import pytest
import torch
from typer.testing import CliRunner

from consensus_cli.cli.app import app
from consensus_cli.data.synthetic import SyntheticConfig, write_synthetic


@pytest.fixture(scope="module")
def touch_data(tmp_path_factory):
    """features_a and a tactile pad; the pad reads nothing for the first 8 steps of each demo (before touch)."""
    from consensus_cli.data.dataset import DemoDataset
    from consensus_cli.diffusion import NoiseSchedule
    from consensus_cli.policy.config import ExpertConfig
    from consensus_cli.policy.expert import ModalityExpert
    from consensus_cli.policy.expert_file import save_expert

    d = tmp_path_factory.mktemp("touch")
    data = d / "demos.h5"
    write_synthetic(data, SyntheticConfig(sources={"features_a": "a", "tactile_left": "b"}, n_demos=6, length=20), seed=0)
    with h5py.File(data, "r+") as f:
        for name in f["data"]:
            f["data"][name]["obs"]["tactile_left"][:8] = 0.0
    torch.manual_seed(0)
    with DemoDataset(data) as ds:
        for modality, key in (("features", "features_a"), ("tactile", "tactile_left")):
            keys = [key, "robot_state"]
            cfg = ExpertConfig.with_size("tiny", modality=modality, obs_keys=keys[:1], num_subpolicies=1)
            expert = ModalityExpert(cfg, {k: ds.obs_shapes[k] for k in keys}, dict(ds.stats), NoiseSchedule())
            save_expert(d / f"{modality}.st", expert, {"dataset": data.name, "task": ds.task,
                                                       "collection_seeds": list(ds.collection_seeds)})
    return d


def _compose(d, weights, name):
    from consensus_cli.training.compose import compose

    compose([d / "features.st", d / "tactile.st"], d / f"{name}.json", weights=weights)
    return d / f"{name}.json"


def test_phases_weights_and_the_loss_optimal_weight(touch_data):
    from consensus_cli.evaluation.phase_loss import phase_losses

    d = touch_data
    data = d / "demos.h5"
    run = lambda m: phase_losses(m, data, split="train", draws=2, seed=3)  # noqa: E731
    equal, first = run(_compose(d, [0.5, 0.5], "equal")), run(_compose(d, [1.0, 0.0], "first"))
    pre, post = equal["pre_contact"], equal["post_contact"]
    assert pre["windows"] > 0 and post["windows"] > 0 and pre["windows"] + post["windows"] == equal["windows"]
    assert equal["episodes_touched"] == equal["episodes"]
    assert pre["weights"] == pytest.approx({"features": 0.5, "tactile": 0.5})
    assert pre["loss_composed"] == pytest.approx(pre["loss_equal"], rel=1e-5)
    # the same noise draws whatever the weights: an expert's own loss and the optimum depend on the experts alone
    assert first["pre_contact"]["loss"] == equal["pre_contact"]["loss"]
    assert first["pre_contact"]["loss_composed"] == pytest.approx(first["pre_contact"]["loss"]["features"], rel=1e-5)
    parts = pre["loss_by_action_part"]
    assert set(parts) == {"ee_pos", "ee_rot6d", "gripper"}
    assert sum(parts[p]["tactile"] * n for p, n in (("ee_pos", 3), ("ee_rot6d", 6), ("gripper", 1))) / 10 == \
        pytest.approx(pre["loss"]["tactile"], rel=1e-4)  # the parts' losses average to the whole
    # composed at the pre-contact optimum, the pre-contact loss is at most any other weight's
    w = pre["loss_optimal_weight"]["features"]
    assert 0.0 <= w <= 1.0
    best = run(_compose(d, [w, 1.0 - w], "best"))["pre_contact"]["loss_composed"]
    assert best <= min(pre["loss_equal"], *pre["loss"].values()) + 1e-7


def test_the_command_prints_the_phases_and_refuses_a_single_expert(touch_data, tmp_path):
    d = touch_data
    m = _compose(d, [0.5, 0.5], "cli")
    res = CliRunner().invoke(app, ["phase-loss", str(m), "--data", str(d / "demos.h5"), "--split", "train",
                                   "--draws", "1", "--out", str(tmp_path / "p.json")])
    assert res.exit_code == 0, res.output
    assert "loss-optimal weight on features" in res.output and (tmp_path / "p.json").is_file()
    res = CliRunner().invoke(app, ["phase-loss", str(d / "features.st"), "--data", str(d / "demos.h5")])
    assert res.exit_code != 0 and "composes one expert" in res.output
