"""modality-probe: a classifier per modality predicts the next gripper command; touch must win where it decides."""

import numpy as np
import pytest
from typer.testing import CliRunner

from consensus_cli.cli.app import app
from consensus_cli.data.dataset import Episode, write_dataset
from consensus_cli.errors import ConsensusError
from consensus_cli.evaluation.modality_probe import ProbeConfig, modality_probe


def _touch_decides(path, n=40, seed=0):
    """Close at step 5, touch from 6, decide at 15: a thin line -> keep and lift, a full band -> open.
    Robot state and the `features_x` key are noise, so only touch can tell the outcome."""
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n):
        T, keep = 20, bool(rng.integers(2))
        act = np.zeros((T, 10), np.float32)
        act[5:, 9] = 1.0
        if keep:
            act[15:, 2] = 0.01 * np.arange(1, 6)  # lift while closed
        else:
            act[15:, 9] = 0.0
        tac = np.zeros((T, 12, 32), np.float32)
        rows = slice(5, 7) if keep else slice(2, 10)
        tac[6:16, rows] = 0.8
        eps.append(Episode(obs={"robot_state": rng.normal(size=(T, 16)).astype(np.float32),
                                "tactile_left": tac, "features_x": rng.normal(size=(T, 8)).astype(np.float32)},
                           actions=act, rewards=np.zeros(T, np.float32), dones=np.zeros(T, bool)))
    write_dataset(path, eps, task="synthetic", env_args={}, valid_fraction=0.25, seed=seed)
    return path


def test_touch_stands_out_at_grasp_decisions(tmp_path):
    r = modality_probe(_touch_decides(tmp_path / "d.h5"), ProbeConfig(steps=120))
    probes = r["probes"]
    assert set(probes) == {"state", "features+state", "tactile+state", "all"}
    assert r["decision_windows"] > 0
    assert probes["tactile+state"]["grasp_decisions"] >= 0.9
    assert probes["state"]["grasp_decisions"] < 0.75 and probes["features+state"]["grasp_decisions"] < 0.75
    again = modality_probe(tmp_path / "d.h5", ProbeConfig(steps=120))
    assert again["probes"] == probes  # seeded


def test_modality_probe_cli_and_bad_input(tmp_path):
    data = _touch_decides(tmp_path / "d.h5", n=12)
    res = CliRunner().invoke(app, ["modality-probe", str(data), "--steps", "20", "--out", str(tmp_path / "p.json")])
    assert res.exit_code == 0, res.output
    assert "tactile+state" in res.output and (tmp_path / "p.json").is_file()
    with pytest.raises(ConsensusError, match="lookahead"):
        modality_probe(data, ProbeConfig(lookahead=0))
    res = CliRunner().invoke(app, ["modality-probe", str(tmp_path / "missing.h5")])
    assert res.exit_code != 0 and len(res.output.strip().splitlines()) == 1
