"""Demo collection (serial == parallel), the rollout runner and the sim CLI commands."""

import json

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from consensus_cli.cli.sim_cmds import register
from consensus_cli.errors import ConsensusError
from consensus_cli.evaluation.rollout import check_seed_overlap, run_rollouts, wilson_interval
from consensus_cli.sim.collect import collect_demos
from consensus_cli.sim.scripted import ScriptedExpert


def _app():
    app = typer.Typer()
    register(app)

    @app.command("noop")
    def _noop():  # a second command keeps typer in multi-command mode
        pass

    return app


def test_collect_parallel_equals_serial():
    a = collect_demos("occluded-marker", 2, seed=20, workers=1)
    b = collect_demos("occluded-marker", 2, seed=20, workers=2)
    assert [e.attrs for e in a.episodes] == [e.attrs for e in b.episodes]
    for ea, eb in zip(a.episodes, b.episodes):
        assert np.array_equal(ea.actions, eb.actions)
        for k in ea.obs:
            assert np.array_equal(ea.obs[k], eb.obs[k]), k
        for k in ea.states:
            assert np.array_equal(ea.states[k], eb.states[k]), k
    assert a.env_args == b.env_args
    assert a.env_args["collection_seeds"] == {"start": 20, "stop": 22}


def test_recovery_demonstrations_run_chosen_seeds_under_a_snatch(tmp_path):
    """--perturb snatch: the scripted expert feels the empty grasp, searches on (here wrapping round to
    slot 0) and still succeeds; the episode says it was perturbed, the dataset records the specs."""
    plain = collect_demos("occluded-marker", 1, seed=3)
    rec = collect_demos("occluded-marker", 1, seed=3, perturbations=["snatch"], perturb_fraction=1.0)
    attrs = rec.episodes[0].attrs
    assert attrs["perturbed"] is True and any("snatch marker to slot" in e for e in attrs["perturbation_events"])
    assert attrs["probes"] > plain.episodes[0].attrs["probes"]  # the snatched slot was probed again, empty
    assert len(rec.episodes[0]) > len(plain.episodes[0])
    assert rec.env_args["recovery_perturbations"] == {"specs": ["snatch"], "fraction": 1.0, "kept_perturbed": 1}
    assert "perturbed" not in plain.episodes[0].attrs and "recovery_perturbations" not in plain.env_args
    from consensus_cli.cli.app import app
    from consensus_cli.data.dataset import write_dataset

    write_dataset(tmp_path / "rec.h5", rec.episodes, task="occluded_marker", env_args=rec.env_args, valid_fraction=0.0, seed=3)
    r = CliRunner().invoke(app, ["inspect", str(tmp_path / "rec.h5")], terminal_width=200)
    assert r.exit_code == 0 and "1 of 1 ran under snatch" in r.output, r.output
    for specs, frac, msg in ((["reposition"], 0.5, "runs every seed on its own"), (["snatch"], 0.0, r"in \(0, 1\]"),
                             (["wobble"], 0.5, "unknown perturbation")):
        with pytest.raises(ConsensusError, match=msg):
            collect_demos("occluded-marker", 1, seed=3, perturbations=specs, perturb_fraction=frac)
    r = CliRunner().invoke(_app(), ["collect", "--episodes", "1", "-p", "reposition", "--out", str(tmp_path / "d.h5")])
    assert r.exit_code != 0 and "runs every seed on its own" in r.output and not (tmp_path / "d.h5").exists()


def test_collect_cli_writes_dataset(tmp_path):
    from consensus_cli.data.dataset import DemoDataset

    out = tmp_path / "demos.h5"
    r = CliRunner().invoke(_app(), ["collect", "--task", "occluded-marker", "--episodes", "1", "--seed", "4", "--out", str(out)])
    assert r.exit_code == 0, r.output
    hint = next(line for line in r.output.splitlines() if line.startswith("next: consensus train-expert"))
    args = hint.removeprefix("next: consensus ").split()
    args[args.index("--out") + 1] = str(tmp_path / "rgb.st")
    from consensus_cli.cli.app import app

    r = CliRunner().invoke(app, [*args, "--steps", "1", "--size", "tiny", "--quiet"])
    assert r.exit_code == 0 and (tmp_path / "rgb.st").exists(), r.output  # the hint runs as printed
    with DemoDataset(out) as ds:
        assert ds.collection_seeds == [4]
        ep = ds.read_episode(ds.demo_names[0], with_states=True)
        assert ep.actions.shape[1] == 10 and "marker_pose" in ep.states
        assert ep.obs["rgb_left"].shape[1:] == (96, 128, 3)


class HoldStill:
    """Trivial policy: keep the current pose, gripper open; reports fake consensus weights."""

    obs_keys = ["robot_state"]

    def reset(self):
        self.last_info = {}

    def act(self, obs):
        assert set(obs) == {"robot_state"}
        self.last_info = {"weights": np.array([0.7, 0.3]), "note": "not numeric"}
        return np.concatenate([obs["robot_state"][:9], [0.0]]).astype(np.float32)


def test_rollout_runner_trivial_and_scripted():
    summary, _ = run_rollouts(HoldStill(), task="occluded-marker", episodes=2, seed=500, env_kwargs={"time_limit_s": 0.5})
    d = summary.to_dict()
    assert d["success_rate"] == 0.0 and d["mean_completion_time_s"] == pytest.approx(0.5)
    ep = d["per_episode"][0]
    assert ep["steps"] == 5 and ep["policy_info"]["weights"][0] == [0.7, 0.3] and "note" not in ep["policy_info"]
    summary, frames = run_rollouts(ScriptedExpert(), task="occluded_marker", episodes=1, seed=600, video_episodes=1)
    assert summary.to_dict()["success_rate"] == 1.0 and summary.to_dict()["subtask_rates"]["grasped"] == 1.0
    assert len(frames) == 1 and frames[0][0].ndim == 3


def test_seed_overlap_and_wilson():
    check_seed_overlap(range(100, 110), None)
    check_seed_overlap(range(100, 110), [0, 1, 2])
    with pytest.raises(ConsensusError, match="overlap"):
        check_seed_overlap(range(0, 10), [5, 6])
    with pytest.raises(ConsensusError, match="overlap"):
        check_seed_overlap([3], range(0, 80))
    with pytest.raises(ConsensusError, match=r"pick seed above 79 \(or below 0"):  # the parameter, from Python
        check_seed_overlap([3], range(0, 80))
    with pytest.raises(ConsensusError, match=r"pick --seed above 79 \(or below 0"):  # the CLI's flag
        check_seed_overlap([3], range(0, 80), name=lambda key: "--" + key)


def test_rollout_errors_name_the_parameters():
    """run_rollouts called from Python names its parameters (the rollout command checks them first, by flag)."""
    for kw, msg in (({"episodes": 0}, "episodes must be >= 1, got 0"), ({"workers": 0}, "workers must be >= 1, got 0")):
        with pytest.raises(ConsensusError) as e:
            run_rollouts(ScriptedExpert(), task="occluded-marker", **{"episodes": 1, "seed": 0, **kw})
        assert str(e.value) == msg
    r = CliRunner().invoke(_app(), ["rollout", "scripted", "-n", "0", "--out", "unused.json"])
    assert r.exit_code != 0 and "error: --episodes must be >= 1, got 0" in r.output, r.output
    lo, hi = wilson_interval(5, 10)
    assert 0.2 < lo < 0.5 < hi < 0.8
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)


def test_rollout_and_render_cli(tmp_path):
    app = _app()
    out = tmp_path / "res.json"
    r = CliRunner().invoke(app, ["rollout", "scripted", "--episodes", "1", "--seed", "700", "--out", str(out)])
    assert r.exit_code == 0, r.output
    res = json.loads(out.read_text())
    assert res["success_rate"] == 1.0 and len(res["per_episode"]) == 1 and "success_ci95" in res
    r = CliRunner().invoke(app, ["rollout", "scripted", "--perturb", "tactile-noise:2"])
    assert r.exit_code == 2 and r.output.strip().startswith("error:") and len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(app, ["rollout", str(tmp_path / "missing.json"), "--task", "occluded-marker"])
    assert r.exit_code == 2 and "does not exist" in r.output
    r = CliRunner().invoke(app, ["collect", "--task", "no-such-task"])
    assert r.exit_code == 2 and "'no-such-task' is not one of" in " ".join(r.output.replace("│", " ").split())
    png = tmp_path / "frame.png"
    r = CliRunner().invoke(app, ["render", "--task", "occluded-marker", "--seed", "3", "--out", str(png)])
    assert r.exit_code == 0, r.output
    assert png.stat().st_size > 1000
