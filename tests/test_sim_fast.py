"""The faster simulator senses what the reference simulator (``SimConfig.reference()``, the settings before
the speed-ups) senses.

The trajectories are made here: the scripted expert runs a whole episode in the reference simulator,
which records its actions and every observation; the faster simulator replays those actions open loop.

- Sensor speed-ups alone (physics as before, ``robot_table_contact=True``): tolerance 0, bit for bit.
  They only skip work whose result is known (an unloaded pad reads exact zeros, a blacked-out camera
  is black, a frame is the per-pixel nearest of its static and moving parts): any difference is a bug.
- The default (also without the base/shoulder-table contact, a physics change): see PAD_* below.
"""

import dataclasses
import subprocess
import sys
import textwrap

import numpy as np
import pybullet as p
import pytest

from consensus_cli.sim import make_env, scripted_expert, task_configs

PAD_TOLERANCE = 0.0  # sensor speed-ups alone: exact, see the module docstring

# The default simulator against the reference, along the same open-loop trajectory. Without the shoulder
# rubbing the table the arm tracks its targets up to ~2 mm differently, so a finger reaches a contact a
# physics step earlier or later: the first step of a touch can read a different force, and a band can
# move by a row (2 mm pitch). What must hold is the contact pattern and the pressure on average:
PAD_MEAN_ABS = 0.01  # mean |difference| over the pad-steps where either pad reads anything (full scale 1)
PAD_MAX_ABS = 0.35  # largest single-taxel difference anywhere along the trajectory
PAD_MIN_IOU = 0.75  # footprint (taxels > 0) intersection over union, every pad-step where either reads
PAD_LOADED_STEPS = 2  # pad-steps that read anything: the counts may differ by this many
# The spoon task is left out of this comparison: it turns the spoon in a light squeeze and lets it swing,
# which an open-loop replay does not reproduce under any change of the physics (in a replay with a
# 200 Hz physics step, or without the table contact, the spoon ends elsewhere); its closed-loop expert
# is what the scripted-success measurement checks.


def _reference_env(task: str):
    return make_env(task, sim=task_configs(task)[1].reference())


def _record(env, seed: int) -> tuple[list[np.ndarray], list[dict]]:
    """The scripted expert's actions and the observations after each, in `env`, for one episode."""
    expert = scripted_expert(env.task.name)
    expert.attach_env(env)
    obs, _ = env.reset(seed=seed)
    expert.reset()
    actions, seen = [], [obs]
    while True:
        a = expert.act(obs)
        obs, _, term, trunc, info = env.step(a)
        actions.append(a)
        seen.append(obs)
        if term or trunc:
            return actions, seen, info


@pytest.mark.parametrize("task, seed", [("occluded-marker", 1), ("spoon-reorientation", 0), ("puzzle-insertion", 0)])
def test_sensor_speedups_replay_the_reference_pads_and_images_bit_for_bit(task, seed):
    ref = _reference_env(task)
    assert not ref.sim.cache_static_render and not ref.sim.skip_unloaded_pads and ref.sim.robot_table_contact
    actions, ref_obs, ref_info = _record(ref, seed)
    ref.close()
    assert ref_info["success"]
    env = make_env(task, robot_table_contact=True)
    assert env.sim.cache_static_render and env.sim.skip_unloaded_pads
    assert env.sim.reference() == task_configs(task)[1].reference()
    obs, _ = env.reset(seed=seed)
    loaded = 0
    for t, a in enumerate([None] + actions):
        if a is not None:
            obs, _, _, _, info = env.step(a)
        for k in ("tactile_left", "tactile_right"):
            diff = float(np.abs(obs[k] - ref_obs[t][k]).max())
            assert diff <= PAD_TOLERANCE, (task, t, k, diff)
            loaded += int(obs[k].max() > 0)
        for k in ref_obs[t]:  # the cameras, the point cloud and the robot state too
            assert np.array_equal(obs[k], ref_obs[t][k]), (task, t, k)
    assert loaded > 5  # the trajectory does touch things
    assert info["success"] == ref_info["success"]
    env.close()


def _pads(obs_list) -> np.ndarray:
    return np.stack([np.stack([o["tactile_left"], o["tactile_right"]]) for o in obs_list])  # (T, 2, 12, 32)


@pytest.mark.parametrize("task, seed", [("occluded-marker", 0), ("puzzle-insertion", 0)])
def test_default_simulator_replays_the_reference_pads_within_tolerance(task, seed):
    ref = _reference_env(task)
    actions, ref_obs, ref_info = _record(ref, seed)
    ref.close()
    env = make_env(task)
    assert not env.sim.robot_table_contact
    obs, _ = env.reset(seed=seed)
    new_obs = [obs]
    for a in actions:
        obs, _, _, _, info = env.step(a)
        new_obs.append(obs)
    env.close()
    a, b = _pads(ref_obs), _pads(new_obs)
    diff = np.abs(a - b)
    on_a, on_b = a > 0, b > 0
    flat = lambda x: x.reshape(len(x), 2, -1)  # noqa: E731
    loaded = flat(on_a).any(-1) | flat(on_b).any(-1)  # (T, 2)
    assert loaded.sum() > 20  # the trajectory grasps
    iou = flat(on_a & on_b).sum(-1) / np.maximum(flat(on_a | on_b).sum(-1), 1)
    assert abs(int(flat(on_a).any(-1).sum()) - int(flat(on_b).any(-1).sum())) <= PAD_LOADED_STEPS
    assert iou[loaded].min() >= PAD_MIN_IOU, (np.argwhere(loaded & (iou < PAD_MIN_IOU)), iou[loaded].min())
    assert flat(diff).mean(-1)[loaded].mean() <= PAD_MEAN_ABS, flat(diff).mean(-1)[loaded].mean()
    assert diff.max() <= PAD_MAX_ABS, diff.max()
    assert info["success"] == ref_info["success"]


def test_static_render_is_redone_when_a_static_body_moves_or_a_body_is_added():
    env = make_env("occluded-marker")
    obs, _ = env.reset(seed=2)
    rig, c = env.cameras, env.client
    cfg = rig.config

    def full_render():
        return {s.name: rig.render(s, cfg.width, cfg.height) for s in cfg.cameras}

    def check():
        cached, full = rig.capture(), full_render()
        for name in full:
            assert np.array_equal(cached[name].rgb, full[name].rgb), name
            assert np.array_equal(cached[name].depth, full[name].depth), name

    check()
    p.resetBasePositionAndOrientation(env.task.container_uid, [0.50, 0.08, 0.0], [0, 0, 0, 1], physicsClientId=c)
    check()
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.03, 0.03, 0.03], rgbaColor=[0.1, 0.8, 0.2, 1], physicsClientId=c)
    p.createMultiBody(0, -1, vis, [0.55, 0.0, 0.10], physicsClientId=c)  # a new static body
    check()
    vis = p.createVisualShape(p.GEOM_SPHERE, radius=0.02, rgbaColor=[0.8, 0.8, 0.1, 1], physicsClientId=c)
    p.createMultiBody(0.1, -1, vis, [0.50, -0.05, 0.12], physicsClientId=c)  # and a moving one
    check()
    # the static visuals are shown again after a capture: the third-person view sees the table
    third = env.render()
    assert third.shape == (*env.sim.render_size, 3) and third.std() > 5
    env.close()


def test_a_blacked_out_camera_is_not_rendered_and_the_rest_is_unchanged():
    ref, env = _reference_env("occluded-marker"), make_env("occluded-marker", robot_table_contact=True)
    a, _ = ref.reset(seed=3, options={"blacked_out": ["rgb_left"]})
    b, _ = env.reset(seed=3, options={"blacked_out": ["rgb_left"]})
    assert not b["rgb_left"].any()
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    ref.close()
    env.close()


SNIPPET = textwrap.dedent(
    """
    import hashlib, numpy as np
    from consensus_cli.sim import make_env, scripted_expert
    env = make_env("puzzle-insertion")
    ex = scripted_expert("puzzle-insertion"); ex.attach_env(env)
    obs, _ = env.reset(seed=4); ex.reset()
    h = hashlib.sha256()
    for _ in range(40):
        obs, *_ = env.step(ex.act(obs))
        for k in sorted(obs):
            h.update(k.encode()); h.update(np.ascontiguousarray(obs[k]).tobytes())
    print("HASH", h.hexdigest())
    """
)


def test_fast_simulator_is_deterministic_across_processes():
    """40 steps of a grasp (cameras cached, pads loaded and not) hash the same in two processes."""
    runs = [subprocess.run([sys.executable, "-c", SNIPPET], capture_output=True, text=True, check=True) for _ in range(2)]
    hashes = [[ln for ln in r.stdout.splitlines() if ln.startswith("HASH")][0] for r in runs]
    assert hashes[0] == hashes[1]


def test_bench_reports_steps_per_second_and_phases():
    from consensus_cli.sim import benchmark_env

    r = benchmark_env(steps=3, task="marker")
    assert r["steps"] == 3 and r["steps_per_s"] > 0
    for k in ("physics", "ik", "cameras", "tactile", "pointcloud", "state", "evaluate"):
        assert r[f"ms_{k}"] >= 0.0
    assert r["ms_physics"] > 0 and r["ms_cameras"] > 0
    assert abs(sum(r[f"ms_{k}"] for k in ("physics", "ik", "cameras", "tactile", "pointcloud", "state", "evaluate",
                                             "other")) - r["ms_per_step"]) < 1e-6
    assert dataclasses.is_dataclass(task_configs("marker")[1])
