"""Robot, tactile and camera behaviour in the occluded-marker scene."""

import numpy as np
import pytest

from consensus_cli.sim import make_env
from consensus_cli.sim import robot as rb
from consensus_cli.sim.scripted import PROBE_TCP_Z


def _action(pos, yaw, grip):
    return np.concatenate([pos, rb.rot6d_from_matrix(rb.top_down_rotation(yaw)), [grip]]).astype(np.float32)


def _grasp(env, slot, close_steps=6):
    """Descend open onto `slot`, close, return the last obs/info."""
    task, lay = env.task, env.layout
    xy = task.to_world(lay, (task.slot_centers()[slot], 0.0))
    yaw = lay.container_yaw
    obs = info = None
    for z, grip, n in ((0.16, 0.0, 10), (PROBE_TCP_Z, 0.0, 8), (PROBE_TCP_Z, 1.0, close_steps)):
        for _ in range(n):
            obs, _, _, _, info = env.step(_action([xy[0], xy[1], z], yaw, grip))
    return obs, info


@pytest.fixture(scope="module")
def env():
    e = make_env("occluded-marker")
    yield e
    e.close()


def test_open_gripper_in_free_space_reads_zero_and_camera_changes(env):
    obs0, info = env.reset(seed=5)
    assert obs0["tactile_left"].shape == (12, 32) and obs0["tactile_left"].dtype == np.float32
    assert not info["in_contact"]
    assert np.all(obs0["tactile_left"] == 0) and np.all(obs0["tactile_right"] == 0)
    pos = obs0["robot_state"][:3].copy()
    for _ in range(4):
        obs, _, _, _, info = env.step(_action(pos + [0.1, 0.08, -0.05], 0.3, 0.0))
    assert np.all(obs["tactile_left"] == 0) and np.all(obs["tactile_right"] == 0)
    diff = np.abs(obs["rgb_left"].astype(int) - obs0["rgb_left"].astype(int)).sum(-1)
    assert (diff > 30).sum() > 100, "the left camera frame should change when the arm moves"
    assert obs["pointcloud"].shape == (512, 3)


def test_marker_is_hidden_from_both_cameras(env):
    for seed in range(4):
        env.reset(seed=seed)
        frames = env.cameras.capture(segmentation=True)
        for name, f in frames.items():
            uid = f.seg & ((1 << 24) - 1)
            assert (uid == env.task.container_uid).sum() > 300, f"{name} should see the container"
            assert (uid == env.task.marker_uid).sum() == 0, f"{name} sees the marker (seed {seed})"
            assert (uid == env.task.block_uid).sum() == 0


def _rows_lit(t):
    return int((t.mean(axis=1) > 0.5).sum())


def test_grasp_marker_gives_thin_line_block_gives_band(env):
    env.reset(seed=1)
    obs, info = _grasp(env, env.layout.marker_slot)
    assert info["grasped"] and info["in_contact"]
    for k in ("tactile_left", "tactile_right"):
        assert (obs[k] > 0.2).sum() >= 64, f"{k}: the marker should press a patch of many taxels"
        assert 1 <= _rows_lit(obs[k]) <= 4, "a 16 mm cylinder presses a thin line"
    marker_width = obs["robot_state"][9]
    env.reset(seed=1)
    obs, info = _grasp(env, env.layout.block_slot)
    assert not info["grasped"] and info["in_contact"]
    for k in ("tactile_left", "tactile_right"):
        assert _rows_lit(obs[k]) >= 5, "the flat 16 mm bar presses a full band"
    # the gripper width cannot tell them apart: that is the tactile image's job
    assert abs(obs["robot_state"][9] - marker_width) < 0.002


def test_ik_tracks_target(env):
    env.reset(seed=2)
    target = np.array([0.5, 0.1, 0.15])
    for _ in range(15):
        obs, *_ = env.step(_action(target, 0.2, 0.0))
    # IK is exact; the joint servos (position control) keep a ~0.5 mm offset under gravity load
    assert np.linalg.norm(obs["robot_state"][:3] - target) < 1.5e-3
    R = rb.matrix_from_rot6d(obs["robot_state"][3:9])
    assert np.allclose(R, rb.top_down_rotation(0.2), atol=5e-3)
