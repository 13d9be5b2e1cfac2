"""Fair baselines: a fusion baseline with the parameter count of the composition it is compared with (widths
scaled, within 10%), from the CLI, the library and recipes."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from conftest import one_line_error

from consensus_cli.cli.app import app
from consensus_cli.data.synthetic import SyntheticConfig, write_synthetic
from consensus_cli.errors import ConsensusError
from consensus_cli.policy.config import ExpertConfig
from consensus_cli.policy.expert_file import load_expert
from consensus_cli.training.train_expert import (count_expert_parameters, expert_parameters, file_parameters,
                                                 match_parameters, scale_widths)

runner = CliRunner()
SIM_SHAPES = {"rgb_left": (96, 128, 3), "rgb_right": (96, 128, 3), "tactile_left": (12, 32),
              "tactile_right": (12, 32), "robot_state": (16,)}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    p = tmp_path_factory.mktemp("base") / "demos.h5"
    write_synthetic(p, SyntheticConfig(sources={"rgb_left": "a", "tactile_left": "b"}, n_demos=4, length=12,
                                       image_shape=(24, 32, 3)), seed=0)
    return p


def _cfg(modality, keys, K=2, fusion="none", size="small"):
    return ExpertConfig.with_size(size, modality=modality, obs_keys=keys, num_subpolicies=K, fusion=fusion)


@pytest.mark.parametrize("fusion", ["concat", "moe"])
def test_the_simulators_baselines_match_the_default_composition_within_ten_percent(fusion):
    """The default small rgb (K=2) + tactile (K=2) composition against a K=1 fusion baseline over all four
    streams: about a third of its parameters as is (the tilt issue 31 names), within 10% once matched."""
    stats = None
    rgb = count_expert_parameters(_cfg("rgb", ["rgb_left", "rgb_right"]), SIM_SHAPES, stats)
    tac = count_expert_parameters(_cfg("tactile", ["tactile_left", "tactile_right"]), SIM_SHAPES, stats)
    keys = ["rgb_left", "rgb_right", "tactile_left", "tactile_right"]
    base = _cfg("rgb+tactile", keys, K=1, fusion=fusion)
    assert count_expert_parameters(base, SIM_SHAPES, stats) < 0.4 * (rgb + tac)
    matched = match_parameters(base, SIM_SHAPES, stats, rgb + tac)
    n = count_expert_parameters(matched, SIM_SHAPES, stats)
    assert abs(n - (rgb + tac)) <= 0.10 * (rgb + tac), (n, rgb + tac)
    assert matched.down_dims != base.down_dims and all(w % base.n_groups == 0 for w in matched.down_dims)
    assert matched.embed_dim == base.embed_dim and matched.num_subpolicies == 1


def test_width_scaling_keeps_group_multiples_and_grows_the_count():
    cfg = _cfg("tactile", ["tactile_left"], size="tiny")
    counts = [count_expert_parameters(scale_widths(cfg, f), SIM_SHAPES, None) for f in (0.5, 1.0, 2.0)]
    assert counts[0] < counts[1] < counts[2]
    with pytest.raises(ConsensusError, match="within 10% of 5 parameters"):
        match_parameters(cfg, SIM_SHAPES, None, 5)


def test_cli_trains_a_baseline_matched_to_expert_files_or_a_count(data, tmp_path):
    experts = []
    for m in ("rgb", "tactile"):
        out = tmp_path / f"{m}.st"
        res = runner.invoke(app, ["train-expert", "-m", m, "--data", str(data), "-o", str(out), "--size", "tiny",
                                  "--steps", "2", "--batch-size", "4", "--quiet"])
        assert res.exit_code == 0, res.output
        experts.append(out)
    target = file_parameters(experts)
    out = tmp_path / "concat.st"
    res = runner.invoke(app, ["train-expert", "-m", "rgb+tactile", "--fusion", "concat", "--data", str(data), "-o",
                              str(out), "--size", "tiny", "--steps", "2", "--batch-size", "4", "--quiet",
                              "--match-params", f"{experts[0]},{experts[1]}"])
    assert res.exit_code == 0, res.output
    assert f"(matched to {target:,})" in " ".join(res.output.split())
    ef = load_expert(out)
    n = sum(p.numel() for p in ef.expert.parameters())
    assert abs(n - target) <= 0.10 * target and ef.provenance["matched_parameters"] == target
    assert expert_parameters(data, "rgb+tactile", "tiny", fusion="concat") < n  # the unmatched one is smaller

    def bad(value, words):
        one_line_error(runner.invoke(app, ["train-expert", "-m", "rgb+tactile", "--fusion", "moe", "--data", str(data),
                                           "-o", str(tmp_path / "moe.st"), "--size", "tiny", "--steps", "2",
                                           "--match-params", value]), words)
        assert not (tmp_path / "moe.st").exists()

    bad("12", "within 10% of 12 parameters")
    bad(str(tmp_path / "missing.st"), "does not exist")
    bad(",", "--match-params is empty")


def test_recipes_name_the_entries_a_baseline_matches():
    import tomllib
    from pathlib import Path

    from consensus_cli.experiments.pipeline import build_steps
    from consensus_cli.experiments.recipe import parse_recipe

    mini = Path(__file__).resolve().parent.parent / "recipes" / "mini.toml"
    doc = tomllib.loads(mini.read_text())
    names = [t["name"] for t in doc["train"]]
    doc["train"].append({"name": "cat", "modality": "rgb+tactile", "fusion": "concat", "steps": 2, "size": "tiny",
                         "match_params": names[:2]})
    recipe = parse_recipe(doc)
    step = next(s for s in build_steps(recipe) if s.id == "train:cat")
    assert [m["modality"] for m in step.section["match_specs"]] == [recipe.trained(n).modality for n in names[:2]]
    plain = next(s for s in build_steps(recipe) if s.id == f"train:{names[0]}")
    assert plain.section["match_params"] == [] and "match_specs" not in plain.section
    doc["train"][-1]["match_params"] = ["cat"]
    with pytest.raises(ConsensusError, match=r"train\[\d+\]\.match_params names \[\[train\]\] entries other than"):
        parse_recipe(doc)
