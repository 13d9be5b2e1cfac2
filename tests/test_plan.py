"""`consensus run --plan / --estimate`: what a run would do and why, and its cost measured on this machine."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from consensus_cli.cli.app import app
from consensus_cli.experiments.pipeline import DATA, Ledger, build_steps
from consensus_cli.experiments.plan import (_makespan, estimate_plan, format_seconds,
                                            plan_recipe)
from consensus_cli.experiments.recipe import load_recipe
from consensus_cli.policy.checkpoint import TRAIN_STATE_KIND, save_tensors

MINI = Path(__file__).resolve().parents[1] / "recipes" / "mini.toml"


def test_plan_of_a_new_run_folder_runs_every_step_and_writes_nothing(tmp_path):
    out = tmp_path / "run"
    planned, steps = plan_recipe(load_recipe(MINI), out)
    assert [p.id for p in planned] == [s.id for s in steps] + ["report"]
    assert {(p.state, p.reason) for p in planned} == {("run", "never ran")}
    res = CliRunner().invoke(app, ["run", str(MINI), "--out", str(out), "--plan"])
    assert res.exit_code == 0, res.output
    assert f"{len(planned)} steps to run, 0 to resume" in res.output and "train:rgb" in res.output
    assert not out.exists()
    res = CliRunner().invoke(app, ["run", str(MINI), "--out", str(out), "--plan", "--only", "train:lidar"])
    assert res.exit_code == 2 and "train:lidar" in res.output


def _saved_state(out: Path, name: str, step: int, key: str) -> None:
    state = out / "experts" / f"{name}.st.state"
    state.parent.mkdir(parents=True, exist_ok=True)
    save_tensors(state, {"x": torch.zeros(1)}, TRAIN_STATE_KIND, {"step": step})
    Path(str(state) + ".key").write_text(key)


def test_plan_resumes_a_training_only_from_its_own_saved_state(tmp_path):
    recipe = load_recipe(MINI)
    out = tmp_path / "run"
    (out / "data").mkdir(parents=True)
    (out / DATA).write_bytes(b"demonstrations")  # what the key hashes; no step reads it in a plan
    step = next(s for s in build_steps(recipe) if s.id == "train:rgb")
    _saved_state(out, "rgb", 8, Ledger(out, recipe).run_key(step))
    _saved_state(out, "tactile", 8, "left by another section")

    planned = {p.id: p for p in plan_recipe(recipe, out, only=["train"])[0]}
    assert planned["train:rgb"].state == "resume" and planned["train:rgb"].done_steps == 8
    assert "step 8 of 20" in planned["train:rgb"].reason
    assert planned["train:tactile"].state == "run" and planned["train:tactile"].done_steps == 0
    assert planned["collect"].state == planned["eval:equal"].state == "not selected"
    blocked = {p.id: p for p in plan_recipe(recipe, out, only=["compose:equal"])[0]}["compose:equal"]
    assert blocked.state == "blocked" and "experts/rgb.st" in blocked.reason  # no selected step trains it
    # collecting anew changes the data, so no saved state matches any more
    planned = {p.id: p for p in plan_recipe(recipe, out)[0]}
    assert planned["train:rgb"].state == "run"
    assert (out / "experts" / "rgb.st.state").is_file()  # the plan leaves what it found


@pytest.mark.parametrize("workers", [1, 2])
def test_estimate_times_each_step_and_schedules_the_stages(tmp_path, workers):
    recipe = dataclasses.replace(load_recipe(MINI), workers=workers)
    planned, steps = plan_recipe(recipe, tmp_path / "run")
    lines: list[str] = []
    total = estimate_plan(recipe, planned, steps, timed_steps=1, log=lines.append)
    by = {p.id: p for p in planned}
    for name in ("train:rgb", "train:tactile", "train:state", "router:learned", "joint:tuned"):
        assert by[name].seconds > 0 and not by[name].upper_bound, name
    for name in ("collect", "eval:equal", "robust:equal:occluded", "importance"):
        assert by[name].seconds > 0 and by[name].upper_bound, name
    assert by["compose:equal"].seconds == 0.0
    if workers == 1:  # every stage runs its steps one after another
        assert total == pytest.approx(sum(p.seconds for p in planned))
    else:  # the three trainings share two workers: the stage's wall time is its makespan, said as such
        assert total < sum(p.seconds for p in planned)
        assert any("share 2 processes" in m for m in lines), lines


def test_makespan_of_workers_taking_steps_in_order():
    assert _makespan([3.0, 1.0, 1.0, 1.0], 2) == 3.0
    assert _makespan([1.0, 1.0, 1.0], 2) == 2.0
    assert _makespan([2.0, 2.0], 1) == 4.0
    assert format_seconds(42) == "42 s" and format_seconds(600, True) == "10.0 min (limit)"
    assert format_seconds(3 * 3600 + 1800) == "3.50 h"


def test_the_cost_model_builds_a_matched_baseline_at_its_matched_width():
    """--estimate times the network train_expert will train: a match_params entry at the scaled widths."""
    from consensus_cli.evaluation.bench import net_parameters
    from consensus_cli.experiments.plan import _sim_shapes, net_of_train
    from consensus_cli.experiments.recipe import tomllib

    doc = tomllib.loads((MINI.parent / "occluded_marker_fair.toml").read_text())
    doc["replicates"] = 1
    from consensus_cli.experiments.recipe import parse_recipe

    recipe = parse_recipe(doc)
    shapes, where = _sim_shapes(recipe), "the simulator"
    plain, matched = net_of_train(recipe.trained("concat"), recipe), net_of_train(recipe.trained("concat_matched"), recipe)
    target = sum(net_parameters(net_of_train(recipe.trained(n), recipe), shapes, where) for n in ("rgb", "tactile"))
    assert plain.parameters == 0 and matched.parameters == target
    n = net_parameters(matched, shapes, where)
    assert abs(n - target) <= 0.1 * target and n > 2 * net_parameters(plain, shapes, where)
