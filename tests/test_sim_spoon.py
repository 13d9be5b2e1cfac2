"""Spoon reorientation: the env, the force-controlled grip, its scripted expert and why it needs touch."""

import math

import numpy as np
import pytest

import consensus_cli.sim as sim
from consensus_cli.sim import robot as rb
from consensus_cli.sim.perturbations import apply_perturbations
from consensus_cli.sim.scripted import run_expert_episode
from consensus_cli.sim.tasks.spoon_reorientation import SpoonExpert

from conftest import run_expert_until


def _band_angle(pad: np.ndarray) -> float:
    """Principal direction of a tactile image in degrees: 0 = along the columns, 90 = along the rows."""
    rows, cols = np.nonzero(pad > 0)
    w = pad[rows, cols]
    r, c = rows - np.average(rows, weights=w), cols - np.average(cols, weights=w)
    cov = np.array([[np.average(c * c, weights=w), np.average(c * r, weights=w)],
                    [np.average(c * r, weights=w), np.average(r * r, weights=w)]])
    evals, evecs = np.linalg.eigh(cov)
    v = evecs[:, -1]
    return abs(math.degrees(math.atan2(v[1], v[0]))) % 180


def test_force_controlled_grip_mapping():
    """Below 0.5 the command sets the opening; from 0.5 to 1 it closes with a rising force."""
    class Stub:
        pass

    for cfg, cmd, want_target, want_force in [
        (rb.RobotConfig(), 0.0, rb.FINGER_MAX_OPEN * 0.9, 20.0),
        (rb.RobotConfig(), 0.5, rb.FINGER_MAX_OPEN * 0.45, 20.0),  # position-only gripper: unchanged
        (rb.RobotConfig(grip_force_min_n=0.5), 0.25, rb.FINGER_MAX_OPEN * 0.45, 20.0),
        (rb.RobotConfig(grip_force_min_n=0.5), 0.5, 0.0, 0.5),
        (rb.RobotConfig(grip_force_min_n=0.5), 0.75, 0.0, 10.25),
        (rb.RobotConfig(grip_force_min_n=0.5), 1.0, 0.0, 20.0),
    ]:
        stub = Stub()
        stub.config = cfg
        target, force = rb.Robot.finger_target(stub, cmd)
        assert target == pytest.approx(want_target) and force == pytest.approx(want_force), (cfg, cmd)


@pytest.mark.parametrize("seed", [0, 7])
def test_scripted_expert_reorients_and_places_the_spoon(seed):
    env = sim.make_env("spoon-reorientation")
    r = run_expert_episode(env, seed)
    assert r["success"], r["info"]
    for k in env.task.subtask_keys:
        assert r["info"][k], k
    assert r["completion_time_s"] < env.task.time_limit_s / 1.8
    assert r["expert_stats"]["loosen_steps"] > 0
    env.close()


def test_the_pads_show_the_spoon_turn_and_where_it_hangs_decides_the_placement():
    """The band turns from across the pad to along it; carrying as if the head hung under the TCP misses."""
    env = sim.make_env("spoon-reorientation")
    obs, _ = env.reset(seed=2)
    expert = SpoonExpert()
    expert.attach_env(env)
    expert.reset()
    obs, _ = run_expert_until(env, expert, obs, "loosen")
    flat = _band_angle(obs["tactile_left"] + obs["tactile_right"])
    obs, _ = run_expert_until(env, expert, obs, "squeeze")
    assert 0.2 < obs["tactile_left"].max() < 0.9  # the loosened squeeze (0.6-1.5 N) reads below full scale
    obs, _ = run_expert_until(env, expert, obs, "carry")
    hanging = _band_angle(obs["tactile_left"] + obs["tactile_right"])
    assert math.degrees(env.task.head_down_tilt(env.client)) < 20
    assert abs(flat - 90) > 60, flat  # lying flat: a band along the columns
    assert abs(hanging - 90) < 30, hanging  # hanging: a band along the rows
    # on this seed the pivot slid along the pads: the head hangs ~4 cm off the TCP's vertical
    assert np.linalg.norm(expert.hang[:2]) > 0.03

    obs, _ = env.reset(seed=2)
    expert = SpoonExpert()
    expert.attach_env(env)
    expert.reset()
    obs, _ = run_expert_until(env, expert, obs, "carry")
    straight_down = np.array([0.0, 0.0, expert.hang[2]])
    expert._feel = lambda: setattr(expert, "hang", straight_down)  # a policy that does not feel the hang
    expert._feel()
    obs, info = run_expert_until(env, expert, obs, "done")
    assert not info["success"] and not env.task.in_cup(env.client)
    env.close()


def test_snatch_moves_the_spoon_and_the_expert_regrasps():
    env = apply_perturbations(sim.make_env("spoon-reorientation"), ["snatch"])
    r = run_expert_episode(env, 1001)
    events = r["info"]["perturbation_events"]
    assert len(events) == 1 and events[0]["event"].startswith("snatch spoon")
    assert r["expert_stats"]["regrasps"] >= 1
    assert r["success"], r["info"]
    env.close()
