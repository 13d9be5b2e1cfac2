"""Puzzle insertion: the env, its scripted expert, and why it needs touch (the in-hand offset)."""

import numpy as np
import pytest

import consensus_cli.sim as sim
from consensus_cli.sim.perturbations import apply_perturbations
from consensus_cli.sim.scripted import run_expert_episode
from consensus_cli.sim.tasks.puzzle_insertion import PIECES, PuzzleExpert

from conftest import run_expert_until


@pytest.mark.parametrize("seed", [0, 7])
def test_scripted_expert_inserts_both_pieces(seed):
    env = sim.make_env("puzzle-insertion")
    r = run_expert_episode(env, seed)
    assert r["success"], r["info"]
    for piece in PIECES:
        for stage in ("picked", "placed", "inserted"):
            assert r["info"][f"{piece}_{stage}"], (piece, stage)
    assert r["completion_time_s"] < env.task.time_limit_s / 1.8
    env.close()


def test_in_hand_offset_shows_on_the_pads_and_decides_the_insertion():
    """The offset moves the contact patch across the pads; carrying without correcting it jams the goat."""
    env = sim.make_env("puzzle-insertion")
    centroids = {}
    for offset in (-0.008, 0.008):
        obs, _ = env.reset(seed=3)
        expert = PuzzleExpert()
        expert.attach_env(env)
        expert.reset()
        expert.offsets["goat"] = offset
        obs, _ = run_expert_until(env, expert, obs, "lift")
        pad = obs["tactile_left"] + obs["tactile_right"]
        assert pad.sum() > 0
        cols = pad.sum(axis=0)
        centroids[offset] = float((cols * np.arange(cols.size)).sum() / cols.sum())
        assert abs(expert.in_hand[1] - offset) < 0.002  # the grasp holds the piece where it was taken
    shift = abs(centroids[0.008] - centroids[-0.008])
    assert 6.0 < shift < 10.0, centroids  # 16 mm at 2 mm pitch = 8 columns

    # the same grasp, carried as if it were centred (what a policy without the offset would do)
    obs, _ = env.reset(seed=3)
    expert = PuzzleExpert()
    expert.attach_env(env)
    expert.reset()
    expert.offsets["goat"] = 0.008
    obs, _ = run_expert_until(env, expert, obs, "carry")
    expert._feel = lambda: None  # stop updating: pretend the piece sits at the pad centre
    expert.in_hand = np.array([0.0, 0.0, expert.in_hand[2]])
    obs, info = run_expert_until(env, expert, obs, "retreat")
    assert not env.task.piece_status(env.client, "goat")["inserted"]
    env.close()


def test_snatch_moves_the_piece_and_the_expert_regrasps():
    env = apply_perturbations(sim.make_env("puzzle-insertion"), ["snatch"])
    r = run_expert_episode(env, 1001)
    events = r["info"]["perturbation_events"]
    assert len(events) == 1 and events[0]["event"].startswith("snatch goat")
    assert r["success"], r["info"]
    env.close()
