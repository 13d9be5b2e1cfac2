"""`consensus compare`: success over training seeds and the paired difference of two methods, with
bootstrap intervals; anything but rollout results is one clear line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from consensus_cli.cli.app import app
from consensus_cli.errors import ConsensusError
from consensus_cli.evaluation.compare import bootstrap_ci, compare_results


def _result(path: Path, successes: list[bool], seed: int = 1000, task: str = "occluded_marker") -> Path:
    eps = [{"seed": seed + i, "success": ok, "completion_time_s": 5.0} for i, ok in enumerate(successes)]
    path.write_text(json.dumps({"task": task, "episodes": len(eps), "success_rate": sum(successes) / len(eps),
                                "per_episode": eps}))
    return path


def test_bootstrap_is_seeded_and_refuses_an_empty_group():
    assert bootstrap_ci([[1.0, 0.0, 1.0]]) == bootstrap_ci([[1.0, 0.0, 1.0]])
    with pytest.raises(ValueError):
        bootstrap_ci([[1.0], []])


def test_difference_is_paired_on_the_shared_seeds_and_per_training_seed(tmp_path):
    a = [_result(tmp_path / "a0.json", [True] * 8 + [False] * 2), _result(tmp_path / "a1.json", [True] * 6 + [False] * 4)]
    b = [_result(tmp_path / "b0.json", [True] * 5 + [False] * 5),
         _result(tmp_path / "b1.json", [False] * 2 + [True] * 4, seed=1004)]  # seeds 1004..1009 only
    r = compare_results(a, b)
    assert r["a"]["successes"] == [8, 6] and r["a"]["mean"] == pytest.approx(0.7)
    d = r["difference"]
    # pair 0: 0.8 - 0.5; pair 1, on seeds 1004..1009: a1 has 2 of 6 (1004, 1005), b1 has 4 of 6
    assert d["per_seed"] == pytest.approx([0.3, 2 / 6 - 4 / 6]) and d["shared_episodes"] == [10, 6]
    assert d["mean"] == pytest.approx((0.3 - 1 / 3) / 2)
    lo, hi = d["ci95"]
    assert lo < d["mean"] < hi
    assert d["only_a"] == 3 + 2 and d["only_b"] == 0 + 4
    assert d["b_shared_successes"] == [5, 4]  # B's successes on each pair's shared seeds
    one = compare_results(a, b[:1])  # one reference against every training seed of A
    assert one["difference"]["per_seed"] == pytest.approx([0.3, 0.1])


@pytest.mark.parametrize("make, words", [
    (lambda p: (p / "x.json").write_text("{"), "is not JSON"),
    (lambda p: (p / "x.json").write_text(json.dumps({"experts": []})), "is not a rollout result"),
    (lambda p: _result(p / "x.json", [True], task="puzzle_insertion"), "different tasks"),
    (lambda p: _result(p / "x.json", [True], seed=5000), "share no evaluation seed"),
])
def test_bad_inputs_are_one_line(tmp_path, make, words):
    make(tmp_path)
    a = _result(tmp_path / "a.json", [True, False])
    with pytest.raises(ConsensusError) as e:
        compare_results([a], [tmp_path / "x.json"])
    assert words in str(e.value)


def test_sides_of_different_sizes_compare_every_pair_on_the_seeds_all_ran(tmp_path):
    a = [_result(tmp_path / "a0.json", [True] * 8 + [False] * 2),
         _result(tmp_path / "a1.json", [True] * 4 + [False] * 6)]
    b = [_result(tmp_path / "b0.json", [True] * 5 + [False] * 5), _result(tmp_path / "b1.json", [False] * 10),
         _result(tmp_path / "b2.json", [True] * 3 + [False] * 9, seed=998)]  # 998..1009: 1000 is its third
    d = compare_results(a, b)["difference"]
    assert d["design"] == "every pair" and d["shared_episodes"] == [10] * 6
    # on 1000..1009: A means 0.6; B 0.5, 0.0 and 0.1 (b2 succeeds on 1000 only)
    assert d["mean"] == pytest.approx(0.6 - 0.2)
    assert d["per_seed"] == pytest.approx([0.3, 0.8, 0.7, -0.1, 0.4, 0.3])
    assert d["b_shared_successes"] == [5, 0, 1] * 2
    lo, hi = d["ci95"]
    assert lo < d["mean"] < hi and d["ci95"] == compare_results(a, b)["difference"]["ci95"]  # seeded
    assert compare_results(a, b[:2])["difference"]["design"] == "in order"
    assert compare_results(a, b[:1])["difference"]["design"] == "one reference"
    far = _result(tmp_path / "far.json", [True] * 3, seed=5000)
    with pytest.raises(ConsensusError, match="share no evaluation seed"):
        compare_results(a, [*b, far])


def test_cli_prints_the_difference_and_writes_json(tmp_path):
    a = _result(tmp_path / "a.json", [True] * 40 + [False] * 10)
    b = _result(tmp_path / "b.json", [True] * 10 + [False] * 40)
    res = CliRunner().invoke(app, ["compare", str(a), "vs", str(b), "--out", str(tmp_path / "c.json")])
    assert res.exit_code == 0, res.output
    assert "A - B: +0.600" in res.output and "in order" in " ".join(res.output.split()) and "the interval excludes 0: A is ahead" in res.output
    assert json.loads((tmp_path / "c.json").read_text())["difference"]["mean"] == pytest.approx(0.6)
    res = CliRunner().invoke(app, ["compare", str(a), "vs"])
    assert res.exit_code == 2 and "one 'vs'" in res.output


def test_one_trainings_files_of_other_seed_ranges_join_with_plus(tmp_path):
    first = _result(tmp_path / "a.json", [True] * 3 + [False] * 7)  # seeds 1000..1009
    more = _result(tmp_path / "a_more.json", [True] * 5 + [False] * 15, seed=1010)  # 1010..1029
    ref = _result(tmp_path / "b.json", [False] * 30)
    joined = compare_results([f"{first}+{more}"], [ref])
    assert joined["a"]["episodes"] == [30] and joined["a"]["successes"] == [8]
    assert joined["difference"]["shared_episodes"] == [30]
    assert joined["difference"]["mean"] == pytest.approx(8 / 30)
    # a seed in both parts counts once, where they agree
    again = _result(tmp_path / "again.json", [True] * 3, seed=1000)
    assert compare_results([f"{first}+{again}"])["a"]["episodes"] == [10]
    # a file whose own name holds '+' is read as it is
    plus = _result(tmp_path / "x+y.json", [True, False])
    assert compare_results([plus])["a"]["episodes"] == [2]
    res = CliRunner().invoke(app, ["compare", f"{first}+{more}", "vs", str(ref)])
    assert res.exit_code == 0, res.output
    assert "A - B: +0.267" in res.output


@pytest.mark.parametrize("make, words", [
    (lambda p: _result(p / "x.json", [False, True], seed=1000), "disagree on seed 1000"),
    (lambda p: _result(p / "x.json", [True], seed=2000, task="puzzle_insertion"), "another task"),
    (lambda p: (p / "x.json").write_text(json.dumps({**json.loads(_result(p / "y.json", [True], 2000).read_text()),
                                                      "perturbations": ["occlude-camera:rgb_left"]})),
     "another task, perturbations or time limit"),
])
def test_joined_files_of_different_policies_or_settings_are_refused(tmp_path, make, words):
    a = _result(tmp_path / "a.json", [True, False])
    make(tmp_path)
    with pytest.raises(ConsensusError, match=words):
        compare_results([f"{a}+{tmp_path / 'x.json'}"])
    res = CliRunner().invoke(app, ["compare", f"{a}+{tmp_path / 'missing.json'}"])
    assert res.exit_code != 0 and "missing.json" in res.output
