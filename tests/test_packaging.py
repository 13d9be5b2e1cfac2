"""The package as an installed user meets it: gymnasium registration on import, bundled recipes by name,
Python-version metadata."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from consensus_cli.errors import ConsensusError
from consensus_cli.experiments.recipe import bundled_recipes, load_recipe, resolve_recipe
from consensus_cli.sim.registry import MAX_EPISODE_STEPS, TASKS, task_configs

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("order", ["consensus_cli, gymnasium", "gymnasium, consensus_cli"])
def test_gymnasium_make_after_import_consensus_cli(order):
    """Either import order registers the tasks; the spec carries the time limit as max_episode_steps."""
    code = (f"import {order}\n"
            "import gymnasium as gym\n"
            "env = gym.make('consensus/OccludedMarker-v0')\n"
            "print('steps', env.spec.max_episode_steps, env.unwrapped.max_steps)\n"
            "env.close()\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "steps 140 140" in res.stdout


def test_import_consensus_cli_stays_light():
    """The registration hook must not import gymnasium, torch or pybullet by itself (CLI start-up)."""
    code = "import sys, consensus_cli; print(sorted(m for m in ('gymnasium', 'torch', 'pybullet') if m in sys.modules))"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"


def test_max_episode_steps_match_the_envs_time_limits():
    for name in TASKS:
        task, sim = task_configs(name)
        assert MAX_EPISODE_STEPS[name] == int(round(task.time_limit_s / sim.control_dt_s)), name


def test_bundled_recipes_resolve_by_name_from_anywhere(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # outside the checkout: no recipes/ folder here
    names = bundled_recipes()
    assert {"quickstart", "occluded_marker", "spoon_reorientation", "puzzle_insertion"} <= set(names)
    assert resolve_recipe("quickstart") == names["quickstart"]
    assert resolve_recipe("quickstart.toml") == names["quickstart"]
    assert load_recipe("quickstart").name == "quickstart"
    with pytest.raises(ConsensusError, match="bundled recipe's name.*quickstart"):
        resolve_recipe("no_such_recipe")
    (tmp_path / "quickstart").mkdir()  # a folder by that name is not a recipe file, the bundled one is meant
    assert resolve_recipe("quickstart") == names["quickstart"]
    with pytest.raises(ConsensusError, match="is a directory"):
        resolve_recipe(tmp_path / "quickstart")


def test_consensus_run_takes_a_bundled_recipe_by_name(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from consensus_cli.cli.app import app

    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, ["run", "quickstart", "--out", "runs/q", "--plan"])
    assert res.exit_code == 0, res.output
    assert "collect" in res.output and not (tmp_path / "runs").exists()  # a plan writes nothing
    res = CliRunner().invoke(app, ["run", "no_such_recipe", "--out", "runs/q", "--plan"])
    assert res.exit_code == 2 and "bundled recipe" in res.output


def test_the_checkout_recipes_folder_is_the_bundled_one():
    assert (ROOT / "recipes").resolve() == bundled_recipes()["quickstart"].parent


def test_metadata_has_license_and_no_forced_python_cap():
    from consensus_cli.experiments.recipe import tomllib

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert meta["requires-python"] == ">=3.10"
    assert meta["license"] == "MIT" and (ROOT / "LICENSE").is_file()
    assert meta["authors"] and meta["urls"]


def test_the_top_level_api_resolves_every_name_it_lists():
    import consensus_cli

    for name in consensus_cli.__all__:
        assert getattr(consensus_cli, name) is not None, name
    assert {"train_expert", "compose", "load_policy", "rollout"} <= set(consensus_cli.__all__)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        consensus_cli.nope
