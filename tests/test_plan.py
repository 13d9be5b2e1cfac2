"""`consensus run --plan`: what a run would do with each step, and why."""

from __future__ import annotations

from pathlib import Path

import torch
from typer.testing import CliRunner

from consensus_cli.cli.app import app
from consensus_cli.experiments.pipeline import DATA, Ledger, build_steps, plan_recipe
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
