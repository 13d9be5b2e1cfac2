"""offline-eval: the action error of sampled chunks against held-out demonstrations."""

import json

import numpy as np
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
    assert "first_chunk" in json.loads((tmp_path / "e.json").read_text())
    with pytest.raises(ConsensusError, match="test"):
        offline_action_error(path, split_data, split="test")


def _gripper_episodes():
    """Two demos: probe (close, release), then close and hold to the end; robot_state[0] is the global frame."""
    from consensus_cli.data.dataset import Episode

    grips = [np.array([0] * 3 + [1] * 6 + [0] * 4 + [1] * 7, np.float32), np.array([0] * 5 + [1] * 9, np.float32)]
    eps, n = [], 0
    for g in grips:
        T = len(g)
        act = np.zeros((T, 10), np.float32)
        act[:, 9] = g
        state = np.zeros((T, 16), np.float32)
        state[:, 0] = n + np.arange(T)
        n += T
        eps.append(Episode(obs={"robot_state": state}, actions=act, rewards=np.zeros(T, np.float32),
                           dones=np.zeros(T, bool)))
    return eps


def test_closed_runs_are_released_or_held_and_decide_at_the_first_move():
    from consensus_cli.evaluation.offline import closed_runs

    act = np.zeros((8, 10), np.float32)
    act[:, 9] = [0, 1, 1, 0, 0, 1, 1, 1]
    assert closed_runs(act) == [(1, 3, 3, "released"), (5, 8, 8, "held")]
    act[7, 2] = 0.01  # the held grasp lifts at step 7
    assert closed_runs(act)[1] == (5, 7, 8, "held")
    act[:, 9] = 0
    assert closed_runs(act) == []


def test_grasp_decisions_score_the_gripper_where_a_grasp_is_kept_or_dropped():
    from consensus_cli.data.sampler import WindowSampler
    from consensus_cli.evaluation.offline import grasp_decisions

    eps = _gripper_episodes()
    ws = WindowSampler(eps, ["robot_state"], 16, 2, 8)
    oracle = lambda obs: ws.batch(obs["robot_state"][:, -1, 0].astype(int))["action"]
    always_open = lambda obs: np.zeros((len(obs["robot_state"]), 16, 10), np.float32)
    args = (ws, eps, 8)
    good, bad = grasp_decisions(oracle, *args), grasp_decisions(always_open, *args)
    assert good["held"]["runs"] == 2 and good["released"]["runs"] == 1
    assert good["released"]["windows"] == 6 and good["held"]["windows"] == 7 + 8
    assert good["held"]["demonstrated_open"] == 0.0 and good["held"]["predicted_open"] == 0.0
    assert good["released"]["predicted_open"] == pytest.approx(good["released"]["demonstrated_open"])
    assert 0 < good["released"]["demonstrated_open"] < 1
    assert bad["held"]["predicted_open"] == 1.0 and bad["released"]["predicted_open"] == 1.0


def test_rotation_error_is_the_geodesic_angle_and_degenerate_rows_are_nan():
    import math

    from consensus_cli.evaluation.offline import rotation_error_deg

    def yaw6(deg):
        c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
        return np.array([c, s, 0.0, -s, c, 0.0])  # the first two columns of Rz(yaw)

    err = rotation_error_deg(np.stack([yaw6(10), yaw6(-20), yaw6(0)]), np.stack([yaw6(-20), yaw6(-20), np.zeros(6)]))
    assert err[0] == pytest.approx(30.0, abs=1e-6) and err[1] == pytest.approx(0.0, abs=1e-4)
    assert np.isnan(err[2])
    flip = np.array([1.0, 0, 0, 0, -1.0, 0])  # a half turn about x
    assert rotation_error_deg(flip, yaw6(0)) == pytest.approx(180.0, abs=1e-4)
    parallel = np.array([1.0, 0, 0, 2.0, 0, 0])  # the second column along the first: no rotation
    assert np.isnan(rotation_error_deg(parallel, yaw6(0)))

    from consensus_cli.sim.robot import matrices_from_rot6d, matrix_from_rot6d  # one Gram-Schmidt for both

    assert matrix_from_rot6d(parallel) is None and matrix_from_rot6d(np.zeros(6)) is None
    rng = np.random.default_rng(0)
    for r6 in rng.normal(size=(50, 6)):  # bit for bit as the per-step formula, so old rollouts replay exactly
        x = r6[:3] / np.linalg.norm(r6[:3])
        b = r6[3:] - x * np.dot(x, r6[3:])
        y = b / np.linalg.norm(b)
        ref = np.stack([x, y, np.cross(x, y)], axis=1)
        assert np.array_equal(matrix_from_rot6d(r6), ref) and np.array_equal(matrices_from_rot6d(r6[None])[0], ref)


def test_first_chunk_orientation_scores_a_state_copier_at_the_hold_baseline():
    """Episodes turn to their target yaw in the first action; a policy that copies the state's orientation
    is perfect after the first step but scores the hold baseline on each episode's first window."""
    import math

    from consensus_cli.data.dataset import Episode
    from consensus_cli.data.keys import ROBOT_STATE_KEY
    from consensus_cli.data.sampler import WindowSampler
    from consensus_cli.evaluation.offline import first_chunk_orientation

    def yaw6(deg):
        c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
        return np.array([c, s, 0.0, -s, c, 0.0], np.float32)

    eps = []
    for target in (-15.0, 15.0):
        T = 20
        act = np.zeros((T, 10), np.float32)
        act[:, 3:9] = yaw6(target)
        state = np.zeros((T, 16), np.float32)
        state[0, 3:9] = yaw6(0.0)  # starts at yaw 0, at the target from the second frame on
        state[1:, 3:9] = yaw6(target)
        eps.append(Episode(obs={ROBOT_STATE_KEY: state}, actions=act, rewards=np.zeros(T, np.float32),
                           dones=np.zeros(T, bool)))

    class Copier:
        n_action_steps = 8

        def predict_chunk(self, obs, generator=None):
            rs = obs[ROBOT_STATE_KEY]
            out = np.zeros((rs.shape[0], 16, 10), np.float32)
            out[:, :, 3:9] = rs[:, -1:, 3:9]
            return type("R", (), {"actions": out})

    ws = WindowSampler(eps, [ROBOT_STATE_KEY], 16, 2, 8)
    r = first_chunk_orientation(Copier(), ws, eps, None)
    assert r["episodes"] == 2
    assert r["orientation_error_deg"] == pytest.approx(15.0, abs=1e-3)
    assert r["hold_start_orientation_deg"] == pytest.approx(15.0, abs=1e-3)
