"""Gymnasium API, registration and determinism of the simulated env."""

import subprocess
import sys
import textwrap
import warnings

import gymnasium as gym
import numpy as np
import pytest

import consensus_cli.sim as sim
from consensus_cli.errors import ConsensusError

SNIPPET = textwrap.dedent(
    """
    import hashlib, numpy as np
    from consensus_cli.sim import make_env
    from consensus_cli.sim.scripted import ScriptedExpert
    env = make_env("occluded-marker")
    obs, _ = env.reset(seed=11)
    ex = ScriptedExpert(); ex.attach_env(env); ex.reset()
    h = hashlib.sha256()
    for _ in range(6):
        obs, *_ = env.step(ex.act(obs))
    for k in sorted(obs):
        h.update(k.encode()); h.update(np.ascontiguousarray(obs[k]).tobytes())
    print("HASH", h.hexdigest())
    """
)


def _hash_in_subprocess():
    out = subprocess.run([sys.executable, "-c", SNIPPET], capture_output=True, text=True, check=True)
    return [line for line in out.stdout.splitlines() if line.startswith("HASH")][0]


def test_determinism_across_processes():
    assert _hash_in_subprocess() == _hash_in_subprocess()


@pytest.mark.parametrize("task, gym_id, alias, bad_option, coupled, force_grip", [
    ("occluded_marker", "consensus/OccludedMarker-v0", "Occluded-Marker", "wall_hieght", False, False),
    ("puzzle_insertion", "consensus/PuzzleInsertion-v0", "Puzzle", "clearence", True, False),
    ("spoon_reorientation", "consensus/SpoonReorientation-v0", "Spoon", "cup_hieght", True, True),
])
def test_registration_keys_and_determinism(task, gym_id, alias, bad_option, coupled, force_grip):
    env = gym.make(gym_id)
    assert env.unwrapped.task.name == task
    env.close()
    assert sim.canonical_task(alias) == task
    label = task.replace("_", "-")
    with pytest.raises(ConsensusError, match=f"unknown {label} option"):
        sim.make_env(label, **{bad_option: 0.01})
    env = sim.make_env(label)
    a, info = env.reset(seed=4)
    b, _ = env.reset(seed=4)
    c, _ = env.reset(seed=5)
    assert set(a) == {"rgb_left", "rgb_right", "tactile_left", "tactile_right", "pointcloud", "robot_state"}
    assert set(a) == set(env.sim.observation_keys()) == set(env.observation_space.spaces)  # what recipes check against
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert not np.array_equal(a["rgb_left"], c["rgb_left"])
    assert not np.array_equal(a["pointcloud"], c["pointcloud"])
    assert a["rgb_left"].shape == (96, 128, 3) and a["rgb_left"].dtype == np.uint8
    assert a["robot_state"].shape == (16,) and a["robot_state"].dtype == np.float32
    for k in env.task.subtask_keys + ("success", "in_contact"):
        assert k in info and info[k] is False
    assert "sim_time_s" in info
    assert env.sim.robot.coupled_fingers == coupled
    assert (env.sim.robot.grip_force_min_n is not None) == force_grip
    cfg, sim_cfg = sim.task_configs(alias)  # the same settings, no env built: what the planner reads
    assert sim_cfg == env.sim and cfg == env.task.config
    env.close()
    small = sim.make_env(label, physics_steps=12)
    assert sim.task_configs(label, physics_steps=12)[1] == small.sim != sim_cfg
    small.close()
    with pytest.raises(ConsensusError, match=f"unknown {label} option"):
        sim.task_configs(label, **{bad_option: 0.01})


@pytest.mark.parametrize("task", ["occluded-marker", "puzzle-insertion", "spoon-reorientation"])
def test_check_env_passes(task):
    from gymnasium.utils.env_checker import check_env

    env = sim.make_env(task)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env)
    env.close()


def test_unknown_task_is_refused():
    with pytest.raises(ConsensusError, match="unknown task"):
        sim.make_env("open-drawer")


def test_bad_actions_are_refused():
    env = sim.make_env("occluded-marker")
    env.reset(seed=0)
    with pytest.raises(ConsensusError):
        env.step(np.zeros(7))
    with pytest.raises(ConsensusError):
        env.step(np.full(10, np.nan))
    env.step(np.zeros(10))  # degenerate rotation: keeps the current orientation
    env.close()
