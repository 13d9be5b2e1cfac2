"""The scripted expert solves the occluded-marker task, also after a snatch."""

import pytest

from consensus_cli.sim import make_env
from consensus_cli.sim.perturbations import apply_perturbations
from consensus_cli.sim.scripted import run_expert_episode


@pytest.mark.parametrize("seed", [0, 9])
def test_scripted_expert_succeeds(seed):
    env = make_env("occluded-marker")
    r = run_expert_episode(env, seed)
    assert r["success"], r["info"]
    assert r["completion_time_s"] < env.task.time_limit_s / 1.4
    env.close()


def test_scripted_expert_recovers_from_snatch():
    env = apply_perturbations(make_env("occluded-marker"), ["snatch"])
    r = run_expert_episode(env, 1000)
    assert any("snatch" in e["event"] for e in r["info"]["perturbation_events"])
    assert r["success"]
    env.close()
