"""Recipes with `replicates = N`: every training and evaluation repeated over N training seeds on the same
demonstrations and evaluation seeds; the report's per-seed table and the targets judged on the means."""

from __future__ import annotations

import json
from consensus_cli.experiments.recipe import tomllib  # tomli on Python 3.10
from pathlib import Path

import pytest
from typer.testing import CliRunner

from consensus_cli.cli.app import app
from consensus_cli.errors import ConsensusError
from consensus_cli.experiments.pipeline import build_steps
from consensus_cli.experiments.recipe import TargetSpec, parse_recipe, section_hash
from consensus_cli.experiments.report import evaluate_target, write_report

from test_recipe import PUZZLE_MINI  # tests/ is on the path under pytest

MINI = Path(__file__).resolve().parents[1] / "recipes" / "mini.toml"


def mini_doc(**top) -> dict:
    return {**tomllib.loads(MINI.read_text()), **top}


def test_replicas_train_with_the_next_seeds_and_bind_their_own_experts():
    r = parse_recipe(mini_doc(replicates=3), "mini.toml")
    names = [t.name for t in r.train]
    assert names[:3] == ["rgb", "tactile", "state"] and "rgb-r1" in names and "state-r2" in names
    assert [r.trained(n).seed for n in r.replicas("rgb")] == [0, 1, 2]
    learned = r.policy("learned-r2")
    assert learned.experts == ["rgb-r2", "tactile-r2"] and learned.prior == "state-r2" and learned.seed == 2
    assert r.policy("tuned-r1").init == ["rgb-r1", "tactile-r1"]
    assert r.policy("rgb_only-r1").expert == "rgb-r1"
    assert r.robust_policies() == ["equal", "equal-r1", "equal-r2"]  # the recipe lists "equal" only
    assert r.importance.policy == "equal"  # the analysis stays on the original
    assert r.originals(r.eval_policies()) == ["rgb_only", "equal", "learned", "tuned"]
    # the first replicate's trainings come first, so a cut-short run has one whole set of results
    ids = [s.id for s in build_steps(r) if s.kind == "train"]
    assert ids.index("train:state") < ids.index("train:rgb-r1")
    spec = next(s for s in build_steps(r) if s.id == "train:tactile-r1").kwargs["spec"]
    assert spec.seed == 1 and spec.name == "tactile-r1"


def test_the_original_steps_are_unchanged_so_a_run_folder_stays_up_to_date():
    one = {s.id: section_hash(s.section) for s in build_steps(parse_recipe(mini_doc(), "mini.toml"))}
    three = {s.id: section_hash(s.section) for s in build_steps(parse_recipe(mini_doc(replicates=3), "mini.toml"))}
    assert one.items() <= three.items()
    assert len(three) > len(one)


@pytest.mark.parametrize("edit, words", [
    (lambda d: d.update(replicates=0), "replicates must be >= 1"),
    (lambda d: d.update(replicates="3"), "replicates must be an integer"),
    (lambda d: d["policy"].append({"name": "rgb_only-r1", "kind": "expert", "expert": "tactile"}),
     "policy[4].name 'rgb_only-r1' is the name of replicate 1 of 'rgb_only' (replicates = 2): rename it"),
    (lambda d: d["train"].append({"name": "rgb-r1", "modality": "rgb", "steps": 5}), "train[3].name 'rgb-r1' is the name of replicate 1 of 'rgb'"),
])
def test_bad_replicates_name_the_field(edit, words):
    doc = mini_doc(replicates=2)
    edit(doc)
    with pytest.raises(ConsensusError) as e:
        parse_recipe(doc, "mini.toml")
    assert words in str(e.value)


def _result(path: Path, successes: list[bool], seed: int = 1000) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    eps = [{"seed": seed + i, "success": ok} for i, ok in enumerate(successes)]
    rate = sum(successes) / len(eps)
    path.write_text(json.dumps({"episodes": len(eps), "success_rate": rate, "success_ci95": [max(0, rate - 0.2), min(1, rate + 0.2)],
                                "mean_completion_time_s": 5.0, "per_episode": eps}))


def test_targets_are_judged_on_the_mean_over_training_seeds(tmp_path):
    r = parse_recipe(mini_doc(replicates=2), "mini.toml")
    res = tmp_path / "results"
    _result(res / "equal.json", [True, True, True, False])       # 0.75
    _result(res / "equal-r1.json", [True, False, False, False])  # 0.25
    _result(res / "rgb_only.json", [False, False, False, False])
    _result(res / "rgb_only-r1.json", [True, False, False, False])
    e = evaluate_target(TargetSpec("equal >= 0.6", "success", "equal", 0.6), tmp_path, r)
    assert e["value"] == pytest.approx(0.5) and e["met"] is False  # one seed alone would pass
    assert "0.75, 0.25" in e["detail"] and "results/equal-r1.json" in e["sources"]
    e = evaluate_target(TargetSpec("equal above rgb", "success", "equal", 0.25, over="rgb_only"), tmp_path, r)
    assert e["value"] == pytest.approx((0.75 + 0.0) / 2) and e["met"] is True
    _result(res / "robustness" / "equal__occluded.json", [True, False])
    occluded = TargetSpec("occluded", "success", "equal@occluded", -0.15, over="equal")
    e = evaluate_target(occluded, tmp_path, r)
    assert e["value"] is None and e["met"] is None and "1 of 2 training seeds run" in e["detail"]
    _result(res / "equal-r1.json", [False, False, False, False])  # now replicate 1 has nothing to lose
    _result(res / "robustness" / "equal-r1__occluded.json", [False, False])
    e = evaluate_target(occluded, tmp_path, r)
    assert e["met"] is None and e["untestable"] and "none of the shared seeds in training seed(s) 1" in e["detail"]


def test_report_gives_each_method_per_seed_and_its_mean(tmp_path):
    r = parse_recipe(mini_doc(replicates=2), "mini.toml")
    res = tmp_path / "results"
    for name, a, b in [("rgb_only", [False, True], [False, False]), ("equal", [True, True], [True, False])]:
        _result(res / f"{name}.json", a)
        _result(res / f"{name}-r1.json", b)
    _result(res / "robustness" / "equal__occluded.json", [True, False])
    _result(res / "robustness" / "equal-r1__occluded.json", [False, False])
    text = write_report(r, tmp_path).read_text()
    assert "### Over 2 training seeds" in text
    assert "| equal | 2/2, 1/2 | 0.75 [" in text and "| 0.50-1.00 | 5.0 |" in text
    assert "| learned | –, – | 0 of 2 run | – | – |" in text
    # consensus compare's numbers: the mean with its interval, and -0.5 on both seeds' shared episodes
    assert "| occluded | equal | 0.50, 0.00 | 0.25 [0.00, 0.75] | -0.50 [-1.00, +0.00] |" in text
    assert (tmp_path / "plots" / "success.png").read_bytes()[:4] == b"\x89PNG"


# the puzzle miniature of test_recipe.py, repeated over two training seeds, with a target to judge on the means
REPLICATED = PUZZLE_MINI.replace("workers = 1\n", "workers = 1\nreplicates = 2\n", 1) + """
[[target]]
claim = "equal weights above RGB only"
kind = "success"
value = "equal"
over = "rgb_only"
at_least = 0.0
"""


def test_a_replicated_recipe_runs_end_to_end(tmp_path, one_thread):
    recipe = tmp_path / "rep.toml"
    recipe.write_text(REPLICATED)
    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["run", str(recipe), "--out", str(out)])
    assert res.exit_code == 0, res.output
    a, b = (out / "experts" / "rgb.st").read_bytes(), (out / "experts" / "rgb-r1.st").read_bytes()
    assert a != b  # another training seed, another expert
    m = json.loads((out / "policies" / "equal-r1.json").read_text())
    assert [e["path"] for e in m["experts"]] == ["../experts/rgb-r1.st", "../experts/tactile-r1.st"]
    for name in ("equal-r1", "rgb_only-r1"):
        assert json.loads((out / "results" / f"{name}.json").read_text())["episodes"] == 1
    assert (out / "results" / "robustness" / "equal-r1__snatch.json").is_file()
    report = (out / "report.md").read_text()
    assert "### Over 2 training seeds" in report and "mean over 2 training seeds" in report
    assert json.loads((out / "steps.json").read_text())["steps"]["importance"]["info"]  # on the original only
