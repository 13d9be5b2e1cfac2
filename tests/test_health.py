"""The sensor health check (policy/health.py): its rules on synthetic streams, the composed policy's drop and
fail-safe on both sampling paths, sensor faults injected in the pybullet sim (camera NaN / frozen / black, pad
NaN / frozen / dead) and what the rollout records; no false positive on a normal episode with contact; and the
per-chunk progress of rollout and importance."""

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from conftest import one_line_error
from consensus_cli.cli.app import app
from consensus_cli.errors import ConsensusError
from consensus_cli.evaluation.rollout import run_rollouts
from consensus_cli.policy.composed import ComposedPolicy, load_policy
from consensus_cli.policy.health import HealthCheck
from consensus_cli.sim.perturbations import apply_perturbations, parse_perturbations

SHORT = {"time_limit_s": 1.2}  # 12 control steps: two chunks of 8 actions
EXPERTS = [("rgb", ["rgb_left", "robot_state"]), ("tactile", ["tactile_left", "tactile_right", "robot_state"])]


class Recording(ComposedPolicy):
    """Records every action it returns in last_info: equal policy_info then means bitwise equal actions."""

    def act_many(self, states, observations):
        actions = super().act_many(states, observations)
        for s, a in zip(states, actions):
            s.last_info = {**s.last_info, "action": a.astype(np.float64).tolist()}
        return actions


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
    """Untrained tiny rgb and tactile experts with the simulator's shapes, composed 0.5 / 0.5."""
    from consensus_cli.evaluation.bench import build_default_policies

    return build_default_policies(tmp_path_factory.mktemp("health"), "tiny")[0]


def _policy(path, health=None, recording=False):
    pol = load_policy(path)
    if recording:
        pol.__class__ = Recording
    pol.health = health
    return pol


# --- the rules, on synthetic streams ---------------------------------------------------------------
def _obs(t: int, *, cam=None, left=None, right=None, width=0.09, move=True, state=None):
    rs = np.zeros(16, np.float32)
    rs[0] = 0.01 * t if move else 0.0  # the end effector moves 1 cm per step
    rs[9] = width
    rng = np.random.default_rng(t)
    return {"rgb_left": rng.integers(1, 255, (4, 5, 3), dtype=np.uint8) if cam is None else cam,
            "tactile_left": np.zeros((3, 4), np.float32) if left is None else left,
            "tactile_right": np.zeros((3, 4), np.float32) if right is None else right,
            "robot_state": rs if state is None else state}


def _run(frames, check=HealthCheck(frozen_steps=4, dead_pad_steps=4)):
    mon = check.monitor(EXPERTS)
    for o in frames:
        mon.observe(o)
    return mon


@settings(max_examples=25, deadline=None, derandomize=True)
@given(st.integers(0, 10_000), st.integers(5, 30))
def test_normal_streams_never_fault(seed, steps):
    """Changing images, untouched pads (exact zeros, the resting reading), pads in a squeeze that read alike
    on both fingers, a saturated pad held still in a steady grasp: no fault."""
    rng = np.random.default_rng(seed)
    squeeze = rng.random((3, 4)).astype(np.float32) + 0.1
    frames = []
    for t in range(steps):
        phase = (t // 5) % 3  # free space, squeeze (both pads, changing), steady saturated grasp
        pads = [None, None] if phase == 0 else (
            [squeeze * (1 + t % 2), squeeze] if phase == 1 else [np.ones((3, 4), np.float32)] * 2)
        frames.append(_obs(t, left=pads[0], right=pads[1], width=0.09 if phase == 0 else 0.016))
    mon = _run(frames)
    assert mon.events == [] and not mon.faulty().any() and not mon.fail_safe


def test_each_rule_and_its_boundary():
    cam = np.full((4, 5, 3), 7, np.uint8)
    # frozen camera: 4 identical frames while the arm moves; not while it stands still
    mon = _run([_obs(t, cam=cam if t >= 2 else None) for t in range(8)])
    assert mon.events[0] == {"step": 5, "expert": "rgb", "kind": "frozen", "key": "rgb_left"}
    assert not _run([_obs(t, cam=cam, move=False) for t in range(8)]).events
    assert not _run([_obs(t, cam=cam if t >= 2 else None) for t in range(5)]).events  # 3 identical: not yet
    # black camera at once; NaN pad at once; both clear when the stream recovers
    mon = _run([_obs(t, cam=np.zeros((4, 5, 3), np.uint8) if t == 3 else None) for t in range(5)])
    assert mon.events == [{"step": 3, "expert": "rgb", "kind": "black", "key": "rgb_left"},
                          {"step": 4, "expert": "rgb", "kind": "black", "key": "rgb_left", "cleared": True}]
    nan = np.full((3, 4), np.nan, np.float32)
    assert _run([_obs(t, left=nan if t >= 1 else None) for t in range(3)]).faults() == [None, "nan"]
    # dead pad: zeros while the partner reads a squeeze and the gripper is closed, for 4 steps
    touch = np.full((3, 4), 0.5, np.float32)
    dead = [_obs(t, right=touch, width=0.016) for t in range(4)]
    assert _run(dead).events == [{"step": 3, "expert": "tactile", "kind": "black", "key": "tactile_left"}]
    assert not _run(dead[:3]).events
    assert not _run([_obs(t, right=touch, width=0.09) for t in range(6)]).events  # an open gripper: a brush
    # frozen pad: an identical non-zero reading while the width changes; not in a steady grasp
    widths = [0.016, 0.016, 0.020, 0.030, 0.040]
    assert _run([_obs(t, left=touch, right=touch, width=w) for t, w in enumerate(widths)]).faults() == [None, "frozen"]
    assert not _run([_obs(t, left=touch, right=touch, width=0.016) for t in range(8)]).events


def test_faulty_robot_state_is_every_expert_and_the_fail_safe_holds():
    frames = [_obs(t) for t in range(3)]
    bad = np.full(16, np.nan, np.float32)
    mon = _run(frames + [_obs(3, state=bad)])
    assert mon.faults() == ["nan", "nan"] and mon.fail_safe
    assert {"step": 3, "expert": "all", "kind": "fail-safe"} in mon.events
    last = np.arange(10, dtype=np.float32)
    hold = mon.hold_action(last)
    np.testing.assert_array_equal(hold[:9], frames[-1]["robot_state"][:9])  # the newest finite pose at the onset
    assert hold[9] == last[9]  # and the last gripper command
    with pytest.raises(ConsensusError, match="never finite"):
        _run([_obs(0, state=bad)]).hold_action(None)
    with pytest.raises(ConsensusError, match="^health check frozen_steps must be a whole number >= 2"):
        HealthCheck(frozen_steps=1)
    # an expert of manual weight 0 never composes: the others faulty is the fail-safe
    nan_cam = np.full((4, 5, 3), np.nan, np.float32)
    mon = HealthCheck().monitor(EXPERTS, [True, False])
    mon.observe(_obs(0, cam=nan_cam))
    assert mon.faults() == ["nan", None] and mon.fail_safe


def test_zero_weight_survivor_is_held_not_an_error(tiny_policy, one_thread):
    base = _policy(tiny_policy)
    pol = ComposedPolicy(base.expert_files, weights=[1.0, 0.0], health=HealthCheck())
    obs = {k: v[0, -1] for k, v in _history(pol, B=1).items()}
    obs["rgb_left"] = np.full(obs["rgb_left"].shape, np.nan, np.float32)
    pol.reset()
    action = pol.act(obs)
    assert pol.state.health.fail_safe and pol.last_info["fail_safe"]
    np.testing.assert_array_equal(action[:9], obs["robot_state"][:9])


# --- the composed policy's drop, on both paths -----------------------------------------------------
def _history(pol, B=2, seed=0):
    rng = np.random.default_rng(seed)
    shapes = {k: s for e in pol.experts for k, s in e.obs_shapes.items()}
    out = {}
    for k, s in shapes.items():
        if k.startswith("rgb"):
            out[k] = rng.integers(0, 255, (B, pol.n_obs_steps, *s), dtype=np.uint8)
        else:
            out[k] = rng.random((B, pol.n_obs_steps, *s)).astype(np.float32)
    return out


@pytest.mark.parametrize("reference", [False, True])
def test_predict_chunk_drops_the_faulty_expert_per_sample(tiny_policy, one_thread, reference):
    pol = _policy(tiny_policy)
    hist = _history(pol)
    hist["tactile_left"][0, -1] = np.nan  # sample 0's pad went NaN; sample 1 is healthy
    gens = lambda: [torch.Generator().manual_seed(s) for s in (1, 2)]  # noqa: E731
    faults = np.array([[False, True], [False, False]])
    res = pol.predict_chunk(hist, generator=gens(), faults=faults, reference=reference)
    assert np.all(np.isfinite(res.actions))
    np.testing.assert_allclose(res.weights, [[1.0, 0.0], [0.5, 0.5]], atol=1e-6)
    assert res.info_of(0)["faulty"] == ["tactile"] and "faulty" not in res.info_of(1)
    plain = pol.predict_chunk(hist, generator=gens(), reference=reference)
    assert np.array_equal(plain.actions[1], res.actions[1])  # another row's fault leaves a row's bits alone
    pol.set_failed(["tactile"])  # the same as the tactile expert missing
    hist["tactile_left"][0, -1] = 0.0
    missing = pol.predict_chunk({k: v[:1] for k, v in hist.items()}, generator=gens()[:1], reference=reference)
    np.testing.assert_allclose(missing.actions[0], res.actions[0], atol=1e-4)


def test_router_drop_equals_the_missing_expert(tiny_policy, one_thread):
    from consensus_cli.policy.router import Router

    base = _policy(tiny_policy)
    # the router reads the experts' embeddings: build one that fits them, with a non-zero last layer
    from consensus_cli.policy.expert import ModalityExpert, to_tensors

    tens = to_tensors(_history(base))
    dims = [ModalityExpert.embedding(e.conditions(e.normalize_obs(tens))).shape[-1] for e in base.experts]
    router = Router(dims, [len(e.subpolicies) for e in base.experts])
    torch.nn.init.normal_(router.mlp[-1].weight, std=0.5)
    pol = ComposedPolicy(base.expert_files, router=router)
    hist = _history(pol)
    res = pol.predict_chunk(hist, generator=[torch.Generator().manual_seed(s) for s in (1, 2)],
                            faults=np.array([[True, False], [False, False]]))
    assert res.weights[0].tolist() == [0.0, 1.0] and 0.0 < res.weights[1, 0] < 1.0
    plain = pol.predict_chunk(hist, generator=[torch.Generator().manual_seed(s) for s in (1, 2)])
    assert np.array_equal(plain.weights[1], res.weights[1]) and plain.weights[0, 0] != 0.0


# --- faults injected in the simulator --------------------------------------------------------------
@pytest.mark.parametrize("spec,expert,kind,detected", [
    ("camera-nan:rgb_left@2", "rgb", "nan", 2),
    ("camera-frozen:left@1", "rgb", "frozen", 4),  # frames 1..4 alike: 4 in a row
    ("camera-black:rgb_right@3", "rgb", "black", 3),
    ("tactile-nan:right@5", "tactile", "nan", 5),
])
def test_injected_fault_is_detected_dropped_and_recorded(tiny_policy, one_thread, spec, expert, kind, detected):
    pol = _policy(tiny_policy, HealthCheck(frozen_steps=4))
    summary, _ = run_rollouts(pol, task="occluded-marker", episodes=1, seed=3000, perturbations=[spec],
                              env_kwargs=SHORT)
    ep = summary.episodes[0]
    key = parse_perturbations([spec])[0].sensor
    assert ep.error is None and ep.steps == 12
    assert ep.faults == [{"step": detected, "expert": expert, "kind": kind, "key": key}]
    assert ep.events[0]["event"] == f"{spec.split(':')[0]} {key}"
    w = ep.policy_info["weights"]
    other = "tactile" if expert == "rgb" else "rgb"
    assert w[0] == {"rgb": 0.5, "tactile": 0.5}  # chunk 0, before the fault
    assert w[8] == {expert: 0.0, other: 1.0}  # chunk 1 (step 8): the faulty expert dropped, renormalized
    d = summary.to_dict()
    assert d["sensor_faults"]["faults"] == {f"{expert} {kind}": 1} and d["per_episode"][0]["faults"] == ep.faults
    json.dumps(d)


def _drive_scripted(policy, spec, seed=0, steps=34):
    """The scripted expert drives (it grasps); the composed policy sees the faulty observations alongside."""
    from consensus_cli.sim import make_env, scripted_expert

    env = apply_perturbations(make_env("occluded_marker", time_limit_s=steps / 10), [spec] if spec else [])
    ex = scripted_expert("occluded_marker")
    ex.attach_env(env)
    obs, _ = env.reset(seed=seed)
    ex.reset()
    policy.reset()
    infos, contact = [], 0
    while True:
        policy.act({k: obs[k] for k in policy.obs_keys})
        infos.append(policy.last_info)
        obs, _, term, trunc, info = env.step(ex.act(obs))
        contact += bool(obs["tactile_left"].any() and obs["tactile_right"].any())
        if term or trunc:
            break
    env.close()
    return policy.state.health.events, infos, contact


@pytest.mark.parametrize("spec,kind,detected", [("tactile-dead:left@12", "black", 19),
                                                ("tactile-frozen:left@16", "frozen", 25)])
def test_pad_faults_in_a_real_grasp(tiny_policy, one_thread, spec, kind, detected):
    """Seed 0's scripted grasp closes on the marker at step 15 and opens at 24: a dead left pad reads nothing
    while the right one reads the squeeze; a frozen one keeps its squeeze while the fingers open."""
    pol = _policy(tiny_policy, HealthCheck(frozen_steps=5, dead_pad_steps=5))
    events, infos, _ = _drive_scripted(pol, spec)
    assert events[0] == {"step": detected, "expert": "tactile", "kind": kind, "key": "tactile_left"}
    chunk = 8 * (detected // 8 + 1)  # the next chunk drops it
    assert infos[chunk]["new_chunk"] and infos[chunk]["weights"] == {"rgb": 1.0, "tactile": 0.0}
    assert infos[chunk]["faulty"] == ["tactile"]


def test_no_false_positive_with_contact_and_same_actions(tiny_policy, one_thread):
    """A whole scripted episode with two grasps (contact on both pads) raises nothing with the default rules;
    and the tiny policy's own episode gives the same actions with the check on as off."""
    events, infos, contact = _drive_scripted(_policy(tiny_policy, HealthCheck()), None, steps=140)
    assert contact >= 15 and events == [] and not any("faulty" in i for i in infos)
    kw = dict(task="occluded-marker", episodes=1, seed=3001, env_kwargs=SHORT)
    on, _ = run_rollouts(_policy(tiny_policy, HealthCheck(), recording=True), **kw)
    off, _ = run_rollouts(_policy(tiny_policy, None, recording=True), **kw)
    a, b = on.episodes[0].to_dict(), off.episodes[0].to_dict()
    assert a.pop("faults") == [] and "faults" not in b
    assert a == b and "sensor_faults" not in off.to_dict()


def test_lockstep_equals_serial_with_faults_and_fail_safe(tiny_policy, one_thread):
    """Both experts go faulty (camera at 3, pad at 6): the fail-safe holds from step 6; lockstep gives the same
    episodes bit for bit, and the progress counts one unit per chunk, serial and lockstep alike."""
    kw = dict(task="occluded-marker", seed=3000, env_kwargs={"time_limit_s": 2.0},  # 20 steps: 3 chunks' room
              perturbations=["camera-nan:left@3", "tactile-nan:left@6"])
    runs = {}
    for workers in (1, 2):
        ticks = {"total": None, "advances": []}

        def tick(advance=0, total=None, ticks=ticks):
            ticks["total"] = total if total is not None else ticks["total"]
            ticks["advances"].append(advance)

        s, _ = run_rollouts(_policy(tiny_policy, HealthCheck(frozen_steps=4), recording=True), episodes=2,
                            workers=workers, chunk_progress=tick, **kw)
        runs[workers] = (s, ticks)
    (serial, t1), (lock, t2) = runs[1], runs[2]
    assert [e.to_dict() for e in serial.episodes] == [e.to_dict() for e in lock.episodes]
    ep = serial.episodes[0]
    assert {"step": 6, "expert": "all", "kind": "fail-safe"} in ep.faults
    hold = ep.policy_info["action"][8:]  # chunk 1 would start at step 8: the fail-safe holds instead
    assert all(a == hold[0] for a in hold) and ep.policy_info["fail_safe"] == [True] * 12
    assert ep.policy_info["new_chunk"].count(True) == 1
    assert serial.to_dict()["sensor_faults"]["fail_safe_episodes"] == 2
    for t in (t1, t2):  # per episode: chunk 0 sampled (1), then held: the 2 unused chunks when it ends
        assert t["total"] == 6 and sorted(a for a in t["advances"] if a) == [1, 1, 2, 2]


def test_importance_progress_and_health_check(tiny_policy, one_thread, tmp_path):
    from consensus_cli.evaluation.importance import ImportanceConfig, run_importance

    seen = {"total": None, "done": 0}

    def tick(advance=0, total=None):
        seen["total"] = total if total is not None else seen["total"]
        seen["done"] += advance

    summary = run_importance(tiny_policy, cfg=ImportanceConfig(episodes=1, seed=7000, draws=1, max_steps=3),
                             out_dir=tmp_path, health=HealthCheck(), chunk_progress=tick)
    assert seen == {"total": 3, "done": 3} and summary["n_rows"] == 3
    assert summary["sensor_faults"]["per_episode"] == {"0": []}


def test_cli_health_check_and_its_errors(tiny_policy, tmp_path):
    runner = CliRunner()
    out = tmp_path / "ro.json"
    res = runner.invoke(app, ["rollout", str(tiny_policy), "-n", "1", "--seed", "3000", "--time-limit", "0.6",
                              "-p", "camera-black:left@1", "--health-check", "--device", "cpu", "--out", str(out)])
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())
    assert r["sensor_faults"]["faults"] == {"rgb black": 1} and "sensor faults" in res.output
    one_line_error(runner.invoke(app, ["rollout", "scripted", "--health-check", "-n", "1"]), "--health-check")
    one_line_error(runner.invoke(app, ["rollout", str(tiny_policy), "-p", "tactile-dead:middle"]), "unknown pad")
    one_line_error(runner.invoke(app, ["rollout", str(tiny_policy), "--health-frozen-steps", "5"]), "--health-check")
    one_line_error(runner.invoke(app, ["rollout", str(tiny_policy), "--health-check", "--health-frozen-steps", "1"]),
                   "--health-frozen-steps")


def test_health_options_name_the_parameter_in_python_and_the_flag_on_the_cli(tmp_path):
    from consensus_cli.policy.health import health_from_options

    for args, msg in (((False, 5), "frozen_steps sets the health check's frozen rule: add health_check, or drop it"),
                      ((True, 1), "frozen_steps must be a whole number >= 2 (observation steps), got 1")):
        with pytest.raises(ConsensusError) as e:
            health_from_options(*args)
        assert str(e.value) == msg
    runner = CliRunner()
    for cmd in (["rollout", "scripted"], ["importance", str(tmp_path / "p.json")]):
        one_line_error(runner.invoke(app, [*cmd, "--health-frozen-steps", "5", "--out", str(tmp_path / "o")]),
                       "--health-frozen-steps sets the health check's frozen rule: add --health-check, or drop it")
        one_line_error(runner.invoke(app, [*cmd, "--health-check", "--health-frozen-steps", "1", "--out",
                                           str(tmp_path / "o")]),
                       "--health-frozen-steps must be a whole number >= 2 (observation steps), got 1")
    assert not list(tmp_path.iterdir())
