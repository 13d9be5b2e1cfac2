"""report.md's targets: each claim is computed from the result files named in the recipe, on the seeds
both runs share, and a claim whose inputs were not produced says so instead of passing."""

from __future__ import annotations

import json
from consensus_cli.experiments.recipe import tomllib  # tomli on Python 3.10
from pathlib import Path

import pytest

from consensus_cli.errors import ConsensusError
from consensus_cli.experiments.recipe import TargetSpec, parse_recipe
from consensus_cli.experiments.report import evaluate_target

MINI = Path(__file__).resolve().parents[1] / "recipes" / "mini.toml"


def _result(path: Path, successes: dict[int, bool]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    eps = [{"seed": s, "success": ok} for s, ok in successes.items()]
    path.write_text(json.dumps({"episodes": len(eps), "success_rate": sum(successes.values()) / len(eps),
                                "per_episode": eps}))


def test_success_difference_uses_the_seeds_both_runs_share(tmp_path):
    # unperturbed: 4 episodes, 3 successes; perturbed: only the first 2 seeds, 1 success
    _result(tmp_path / "results" / "learned.json", {1000: True, 1001: True, 1002: False, 1003: True})
    _result(tmp_path / "results" / "robustness" / "learned__snatch.json", {1000: True, 1001: False})
    t = TargetSpec("snatch costs <= 15 points", "success", "learned@snatch", -0.15, over="learned")
    e = evaluate_target(t, tmp_path)
    assert e["value"] == pytest.approx(0.5 - 1.0)  # 1/2 vs 2/2 on seeds 1000, 1001 (not 3/4)
    assert e["met"] is False
    alone = evaluate_target(TargetSpec("learned >= 0.7", "success", "learned", 0.7), tmp_path)
    assert alone["value"] == pytest.approx(0.75) and alone["met"] is True


def test_a_loss_bound_against_zero_successes_is_untestable_not_met(tmp_path):
    _result(tmp_path / "results" / "tuned.json", {1000: False, 1001: False})
    _result(tmp_path / "results" / "robustness" / "tuned__occluded.json", {1000: False, 1001: False})
    t = TargetSpec("occluded costs <= 15 points", "success", "tuned@occluded", -0.15, over="tuned")
    e = evaluate_target(t, tmp_path)
    assert e["met"] is None and e["untestable"] and "nothing to lose" in e["detail"]
    _result(tmp_path / "results" / "tuned.json", {1000: True, 1001: False})  # now there is something to lose
    e = evaluate_target(t, tmp_path)
    assert e["met"] is False and not e.get("untestable") and e["value"] == pytest.approx(-0.5)


def test_missing_inputs_are_not_run_rather_than_met(tmp_path):
    e = evaluate_target(TargetSpec("x", "success", "learned", 0.0), tmp_path)
    assert e["met"] is None and e["value"] is None
    e = evaluate_target(TargetSpec("y", "importance", "tactile@post", 2.0, over="tactile@pre"), tmp_path)
    assert e["met"] is None


def test_importance_ratio(tmp_path):
    (tmp_path / "importance").mkdir()
    (tmp_path / "importance" / "importance.json").write_text(json.dumps(
        {"pre_contact": {"rgb": 0.2, "tactile": 0.05}, "post_contact": {"rgb": 0.1, "tactile": 0.15}}))
    e = evaluate_target(TargetSpec("tactile post >= 2x pre", "importance", "tactile@post", 2.0, over="tactile@pre"), tmp_path)
    assert e["value"] == pytest.approx(3.0) and e["met"] is True
    e = evaluate_target(TargetSpec("rgb > tactile pre", "importance", "tactile@pre", 1.0, over="rgb@pre"), tmp_path)
    assert e["value"] == pytest.approx(0.25) and e["met"] is False


def test_weight_target_bounds_the_routers_mean_weight_in_a_phase(tmp_path):
    e = evaluate_target(TargetSpec("rgb leads before contact", "weight", "rgb@pre", 0.6), tmp_path)
    assert e["met"] is None  # no importance run: not run, not passed
    (tmp_path / "importance").mkdir()
    (tmp_path / "importance" / "importance.json").write_text(json.dumps(
        {"pre_contact": {}, "post_contact": {}, "weights_pre_contact": {"rgb": 0.7, "tactile": 0.3},
         "weights_post_contact": {"rgb": 0.55, "tactile": 0.45}}))
    e = evaluate_target(TargetSpec("rgb leads before contact", "weight", "rgb@pre", 0.6), tmp_path)
    assert e["value"] == pytest.approx(0.7) and e["met"] is True
    e = evaluate_target(TargetSpec("touch leads after contact", "weight", "tactile@post", 0.5), tmp_path)
    assert e["value"] == pytest.approx(0.45) and e["met"] is False
    e = evaluate_target(TargetSpec("no such expert", "weight", "audio@post", 0.5), tmp_path)
    assert e["met"] is None


def test_every_result_row_states_its_training_windows():
    doc = tomllib.loads(MINI.read_text())
    recipe = parse_recipe(doc)
    own = {t.name: t.steps * t.batch_size for t in recipe.train}
    for p in recipe.policies:
        n = recipe.training_windows(p.name) - (own[p.prior] if p.prior else 0)  # a prior's training counts too
        if p.kind == "expert":
            assert n == own[p.expert]
        elif p.kind == "manual":
            assert n == sum(own[e] for e in p.experts)
        elif p.kind == "router":
            assert n == sum(own[e] for e in p.experts) + p.steps * p.batch_size


@pytest.mark.parametrize("edit, words", [
    ({"value": "nobody"}, "target[0].value"),
    ({"kind": "weight", "value": "rgb@pre", "over": "tactile@pre"}, "target[0].over is not used"),
    ({"kind": "weight", "value": "rgb", "over": ""}, "modality@pre"),
    ({"value": "equal@rain"}, "condition 'rain'"),
    ({"kind": "vibes"}, "target[0].kind"),
    ({"kind": "importance", "value": "rgb@during", "over": "tactile@pre"}, "modality@pre"),
    ({"kind": "importance", "value": "rgb@pre", "over": ""}, "target[0].over"),
])
def test_bad_targets_name_the_field(edit, words):
    doc = tomllib.loads(MINI.read_text())
    doc["target"][0].update(edit)
    with pytest.raises(ConsensusError, match=words.replace("[", r"\[").replace("]", r"\]")):
        parse_recipe(doc)


@pytest.mark.parametrize("edit, words", [
    ({"kind": "wall-time", "at_least": None}, "target[0].value"),  # a wall-time target has no value
    ({"kind": "wall-time", "value": "", "over": "", "at_least": None}, "target[0].at_most"),
    ({"kind": "wall-time", "value": "", "over": "", "at_least": None, "at_most": 0}, "target[0].at_most"),
    ({"at_most": 45}, "target[0].at_most"),  # a success target takes at_least
    ({"at_least": None}, "target[0].at_least is missing"),
    ({"at_least": float("nan")}, "target[0].at_least must be a finite number"),
])
def test_bad_wall_time_targets_name_the_field(edit, words):
    doc = tomllib.loads(MINI.read_text())
    t = doc["target"][0]
    t.update({k: v for k, v in edit.items() if v is not None})
    for k in [k for k, v in edit.items() if v is None]:
        t.pop(k, None)
    with pytest.raises(ConsensusError, match=words.replace("[", r"\[").replace("]", r"\]")):
        parse_recipe(doc)


def test_wall_time_target_sums_the_steps_and_counts_a_parallel_group_once(tmp_path):
    doc = tomllib.loads(MINI.read_text())
    doc["target"] = [{"claim": "the recipe in <= 1 min", "kind": "wall-time", "at_most": 1.0}]
    recipe = parse_recipe(doc)
    from consensus_cli.experiments.pipeline import build_steps

    steps = build_steps(recipe)
    (t,) = recipe.targets
    e = evaluate_target(t, tmp_path, recipe)  # nothing ran yet: not met, not passed
    assert e["met"] is None and e["value"] is None and "not run" in e["detail"]
    trainings = [s.id for s in steps if s.kind == "train"]
    assert len(trainings) >= 2
    ledger = {"step_ids": [s.id for s in steps], "steps": {s.id: {"seconds": 10.0} for s in steps}}
    for sid in trainings:  # these ran side by side: their group took 12 s of wall time, not 10 s each
        ledger["steps"][sid].update(group="train x2 @ 12:00:00", group_wall_s=12.0)
    (tmp_path / "steps.json").write_text(json.dumps(ledger))
    e = evaluate_target(t, tmp_path, recipe)
    want = 10.0 * (len(steps) - len(trainings)) + 12.0
    assert e["value"] == pytest.approx(want / 60) and e["met"] is (want <= 60)
    t.at_most = want / 60 - 0.01
    assert evaluate_target(t, tmp_path, recipe)["met"] is False


def test_success_plot_takes_a_policy_that_never_succeeded(tmp_path):
    """0/50 gives a Wilson interval whose lower end is 0 (not a rounding error above the rate), and the bar plot
    draws it: a budget run where every method failed once crashed its report here."""
    from consensus_cli.evaluation.rollout import wilson_interval
    from consensus_cli.experiments.report import _bar_plot

    assert wilson_interval(0, 50)[0] == 0.0 and wilson_interval(50, 50)[1] == 1.0
    cis = [wilson_interval(0, 50), wilson_interval(50, 50), (6.9e-18, 0.07)]  # the last as an older file has it
    _bar_plot(tmp_path / "s.png", ["none", "all", "old"], {"success": [0.0, 1.0, 0.0]}, "success", ranges=cis)
    assert (tmp_path / "s.png").read_bytes()[:4] == b"\x89PNG"


def test_a_difference_carries_a_paired_bootstrap_interval(tmp_path):
    from consensus_cli.evaluation.compare import bootstrap_ci

    assert bootstrap_ci([[1.0] * 10]) == (1.0, 1.0)  # no spread, no width
    lo, hi = bootstrap_ci([[1.0, 0.0] * 25])
    assert lo < 0.5 < hi and hi - lo < 0.35 and bootstrap_ci([[1.0, 0.0] * 25]) == (lo, hi)  # seeded
    # 30 of 50 against 20 of 50 on the same seeds: +0.20, and the interval excludes 0
    _result(tmp_path / "results" / "a.json", {1000 + i: i < 30 for i in range(50)})
    _result(tmp_path / "results" / "b.json", {1000 + i: i < 20 for i in range(50)})
    e = evaluate_target(TargetSpec("a above b", "success", "a", 0.15, over="b"), tmp_path)
    assert e["value"] == pytest.approx(0.2) and e["met"] is True
    lo, hi = e["ci95"]
    assert 0.0 < lo < 0.2 < hi < 0.4
    # two training seeds with opposite results: the interval over seeds spans both
    lo2, hi2 = bootstrap_ci([[1.0] * 20, [0.0] * 20])
    assert lo2 == 0.0 and hi2 == 1.0


def test_a_difference_of_runs_on_disjoint_seeds_is_not_judged(tmp_path):
    _result(tmp_path / "results" / "a.json", {1000: True, 1001: True})
    _result(tmp_path / "results" / "robustness" / "a__snatch.json", {2000: False, 2001: False})
    e = evaluate_target(TargetSpec("snatch costs <= 15 points", "success", "a@snatch", -0.15, over="a"), tmp_path)
    assert e["met"] is None and e["value"] is None and "share no evaluation seed" in e["detail"]
