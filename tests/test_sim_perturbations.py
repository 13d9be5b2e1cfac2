"""Perturbation spec parsing, validation and effects."""

import numpy as np
import pytest

from consensus_cli.errors import ConsensusError
from consensus_cli.sim import make_env
from consensus_cli.sim.perturbations import Perturbation, apply_perturbations, parse_perturbation, parse_perturbations


def test_parse_valid_specs():
    assert parse_perturbation("snatch") == Perturbation("snatch")
    assert parse_perturbation("snatch@5") == Perturbation("snatch", start_step=5)
    assert parse_perturbation("occlude-camera:rgb_left@20") == Perturbation("occlude-camera", camera="rgb_left", start_step=20)
    assert parse_perturbation("occlude-camera:right").camera == "rgb_right"
    assert parse_perturbation("reposition").kind == "reposition"
    assert parse_perturbation("tactile-noise:0.1").sigma == pytest.approx(0.1)
    assert parse_perturbation("camera_noise:0.05@3") == Perturbation("camera-noise", sigma=0.05, start_step=3)
    assert str(parse_perturbation("occlude-camera:rgb_left@20")) == "occlude-camera:rgb_left@20"


@pytest.mark.parametrize(
    "spec, msg",
    [
        ("bogus", "unknown perturbation"),
        ("tactile-noise", "needs a sigma"),
        ("tactile-noise:abc", "must be a number"),
        ("tactile-noise:0", r"\(0, 1\]"),
        ("camera-noise:1.5", r"\(0, 1\]"),
        ("camera-noise:nan", r"\(0, 1\]"),
        ("occlude-camera", "needs a camera"),
        ("occlude-camera:rgb_top", "unknown camera"),
        ("snatch:3", "takes no argument"),
        ("snatch@x", "whole number"),
        ("snatch@-1", "cannot parse|>= 0"),
        ("reposition@3", "takes no @STEP"),
        ("", "cannot parse"),
    ],
)
def test_parse_errors(spec, msg):
    with pytest.raises(ConsensusError, match=msg):
        parse_perturbation(spec)


def test_duplicates_refused():
    with pytest.raises(ConsensusError, match="given twice"):
        parse_perturbations(["snatch", "snatch@3"])
    assert len(parse_perturbations(["occlude-camera:rgb_left", "occlude-camera:rgb_right"])) == 2


def test_occlusion_and_noise_effects():
    env = apply_perturbations(make_env("occluded-marker"), ["occlude-camera:rgb_left@2", "tactile-noise:0.1", "camera-noise:0.05"])
    obs, info = env.reset(seed=3)
    assert obs["rgb_left"].max() > 0
    assert obs["tactile_left"].max() > 0, "noise should reach the (otherwise zero) tactile image"
    a = np.concatenate([obs["robot_state"][:9], [0.0]])
    obs, *_ = env.step(a)
    assert obs["rgb_left"].max() > 0
    obs, *_, info = env.step(a)
    assert np.all(obs["rgb_left"] == 0) and obs["rgb_right"].max() > 0
    assert any("occlude" in e["event"] for e in info["perturbation_events"])
    env.close()


def test_reposition_starts_where_the_last_episode_ended():
    env = apply_perturbations(make_env("occluded-marker", time_limit_s=0.3), ["reposition"])
    obs, _ = env.reset(seed=1)
    target = obs["robot_state"][:3] + np.array([0.06, -0.05, 0.02])
    a = np.concatenate([target, obs["robot_state"][3:9], [0.0]])
    done = False
    while not done:
        obs, _, term, trunc, _ = env.step(a)
        done = term or trunc
    end = obs["robot_state"][:3].copy()
    obs2, _ = env.reset(seed=2)
    assert np.linalg.norm(obs2["robot_state"][:3] - end) < 3e-3
    fresh = make_env("occluded-marker").reset(seed=2)[0]
    assert np.linalg.norm(fresh["robot_state"][:3] - end) > 0.03
    env.close()
