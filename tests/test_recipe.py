"""Recipes: validation names the bad field; `consensus run` executes the miniature end to end, skips
up-to-date steps on a re-run, and re-runs only what depends on a changed section."""

from __future__ import annotations

import json
from consensus_cli.experiments.recipe import tomllib  # tomli on Python 3.10
from pathlib import Path

import pytest
from typer.testing import CliRunner

from consensus_cli.cli.app import app
from consensus_cli.errors import ConsensusError
from consensus_cli.experiments.recipe import load_recipe, parse_recipe

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
MINI = RECIPES / "mini.toml"


def mini_doc() -> dict:
    return tomllib.loads(MINI.read_text())


@pytest.mark.parametrize("name", sorted(p.stem for p in RECIPES.glob("*.toml")))
def test_shipped_recipes_parse(name):
    r = load_recipe(RECIPES / f"{name}.toml")
    task = next((t for t in ("puzzle_insertion", "spoon_reorientation") if name.startswith(t)), "occluded_marker")
    assert r.task == task
    assert r.eval_policies(), "every recipe evaluates something"
    tried = r.collect.seed_range()
    assert not set(range(r.evaluate.seed, r.evaluate.seed + r.evaluate.episodes)) & set(tried)


def test_occluded_marker_recipe_follows_the_paper():
    r = load_recipe(RECIPES / "occluded_marker.toml")
    # the paper: 80 demonstrations, 50 evaluation episodes; the shipped recipe evaluates 20 to fit a CPU session
    assert r.collect.episodes == 80 and r.evaluate.episodes >= 20
    kinds = {p.kind for p in r.policies}
    assert {"expert", "manual", "router"} <= kinds
    assert {t.fusion for t in r.train} >= {"none", "concat", "moe"}


@pytest.mark.parametrize("task", ["occluded_marker", "spoon_reorientation", "puzzle_insertion"])
def test_every_task_has_a_paper_size_recipe_with_no_extension(task):
    r = load_recipe(RECIPES / f"{task}_paper.toml")
    assert r.device == "cuda" and r.workers == 1
    assert {t.size for t in r.train if t.fusion == "none"} == {"paper"}
    assert {t.size for t in r.train if t.fusion != "none"} == {"paper-baseline"}
    assert not any(p.gate_silent or p.prior or p.camera_dropout or p.tactile_noise for p in r.policies)
    assert not any(t.camera_dropout or t.tactile_noise for t in r.train) and not r.collect.perturb
    assert r.collect.router_fraction > 0  # the router fits on demonstrations its experts never saw


def _err(doc: dict) -> str:
    with pytest.raises(ConsensusError) as e:
        parse_recipe(doc, "mini.toml")
    return str(e.value)


def test_unknown_key_is_named():
    doc = mini_doc()
    doc["train"][1]["stpes"] = 10
    msg = _err(doc)
    assert "train[1]" in msg and "stpes" in msg
    doc = mini_doc()
    doc["evaluation"] = {}
    assert "evaluation" in _err(doc)


def test_missing_section_is_named():
    doc = mini_doc()
    del doc["collect"]
    assert "collect" in _err(doc)
    doc = mini_doc()
    del doc["evaluate"]["episodes"]
    assert "evaluate.episodes" in _err(doc)


@pytest.mark.parametrize("edit, field", [
    (lambda d: d["train"][0].update(steps=0), "train[0].steps"),
    (lambda d: d["train"][0].update(name="rgb/1"), "train[0].name must be letters"),  # names become file names
    (lambda d: d["train"][1].update(name=d["train"][0]["name"]), "train[1].name '"),  # ... used once
    (lambda d: d["policy"][1].update(name=d["policy"][0]["name"]), "policy[1].name '"),
    (lambda d: d["train"][0].update(size="huge"), "train[0].size"),
    (lambda d: d["train"][0].update(lr="fast"), "train[0].lr"),
    (lambda d: d["train"][0].update(modality="sonar"), "train[0].modality"),
    (lambda d: d["train"][0].update(modality="rgb:rgb_lft"), "train[0].modality names 'rgb_lft'"),  # a misspelt camera
    (lambda d: d["train"][0].update(modality="rgb:tactile_left"), "train[0].modality names 'tactile_left'"),  # not rgb
    (lambda d: d["train"][0].update(modality="rgb:"), "train[0].modality names no keys"),
    (lambda d: d["train"][1].update(fusion="concat"), "train[1].fusion"),
    (lambda d: d["train"][0].update(state_fields=["width"]), "train[0].state_fields"),
    (lambda d: d["train"][0].update(noise_draws=0), "train[0].noise_draws"),
    (lambda d: d["train"][0].update(camera_dropout=1.5), "train[0].camera_dropout"),
    (lambda d: d["train"][1].update(camera_dropout=0.2), "train[1].camera_dropout"),  # tactile: no camera
    (lambda d: d["policy"][1].update(camera_dropout=0.2), "policy[1].camera_dropout"),  # manual: nothing trains
    (lambda d: d["train"][0].update(tactile_noise=0.1), "train[0].tactile_noise"),  # rgb: no pad
    (lambda d: d["train"][1].update(tactile_noise=-0.1), "train[1].tactile_noise"),
    (lambda d: d["policy"][2].update(camera_dropout=2.0), "policy[2].camera_dropout"),
    (lambda d: d["policy"][1].update(tactile_noise=0.1), "policy[1].tactile_noise"),  # manual: nothing trains
    (lambda d: d["policy"][2].update(tactile_noise=-0.1), "policy[2].tactile_noise"),
    (lambda d: d["policy"][2].update(experts=["rgb"], prior="", tactile_noise=0.1), "policy[2].tactile_noise"),  # no pad
    (lambda d: d["policy"][3].update(noise_draws=0), "policy[3].noise_draws"),
    (lambda d: d["policy"][2].update(noise_draws=2), "policy[2].noise_draws"),  # joint policies only
    (lambda d: d["train"][0].update(state_fields=["ee_pos", "ee_pos"]), "train[0].state_fields"),
    (lambda d: d["policy"][3].update(init=[], state_fields=["width"]), "policy[3].state_fields"),
    (lambda d: d["policy"][3].update(state_fields=["ee_pos"]), "policy[3].state_fields"),  # init files carry them
    (lambda d: d["policy"][2].update(state_fields=["ee_pos"]), "policy[2].state_fields"),  # joint policies only
    (lambda d: d["policy"][1].update(weights=[1.0]), "policy[1].weights"),
    (lambda d: d["policy"][1].update(steps=100), "policy[1].steps applies to router and joint"),  # nothing trains
    (lambda d: d["policy"][2].update(lr=2.0), "policy[2].lr must be <= 1"),  # TrainConfig's own bound
    (lambda d: d["policy"][2].update(steps=0), "policy[2].steps must be >= 1, got 0"),
    (lambda d: d["importance"].update(draws=1000), "importance.draws must be <= 64"),  # ImportanceConfig's bound
    (lambda d: d["policy"][2].update(experts=["rgb", "lidar"]), "policy[2].experts"),
    (lambda d: d["policy"][0].update(kind="magic"), "policy[0].kind"),
    (lambda d: d["policy"][1].update(prior="rgb"), "policy[1].prior"),  # not a state expert
    (lambda d: d["policy"][1].update(prior="nobody"), "policy[1].prior"),
    (lambda d: d["policy"][0].update(prior="state"), "policy[0].prior"),  # an expert policy has no product
    (lambda d: d["policy"][1].update(prior="state", prior_strength=2.0), "policy[1].prior_strength"),
    (lambda d: d["policy"][3].update(init=["rgb"]), "policy[3].init"),  # one per modality
    (lambda d: d["policy"][3].update(init=["tactile", "rgb"]), "policy[3].init"),  # in the modalities' order
    (lambda d: d["policy"][2].update(init=["rgb", "tactile"]), "policy[2].init"),  # joint policies only
    (lambda d: d["policy"][0].update(gate_silent=True), "policy[0].gate_silent"),  # one expert: nothing to gate
    (lambda d: d["policy"][1].update(gate_threshold=0.5), "policy[1].gate_threshold"),  # no gate to set
    (lambda d: d["policy"][2].update(gate_threshold=-0.5), "policy[2].gate_threshold"),
    (lambda d: d["policy"][1].update(gate_closed_width=0.005), "policy[1].gate_closed_width"),  # no gate
    (lambda d: d["policy"][1].update(gate_dead_camera=True), "policy[1].gate_dead_camera"),  # no gate
    (lambda d: d["policy"][2].update(gate_silent=True, gate_dead_camera="yes"), "policy[2].gate_dead_camera"),
    (lambda d: d["policy"][1].update(experts=["tactile", "state"], gate_silent=True, gate_dead_camera=True),
     "policy[1].gate_dead_camera gates camera experts"),  # no camera expert to leave out
    (lambda d: d["policy"][2].update(gate_silent=True, gate_closed_width=float("nan")), "policy[2].gate_closed_width"),
    (lambda d: d["evaluate"].update(seed=5), "evaluate.seed"),
    (lambda d: d["evaluate"].update(sampler="euler"), "evaluate.sampler"),
    (lambda d: d["robustness"]["conditions"].update(bad=["occlude-camera:rgb_top"]), "robustness.conditions.bad"),
    (lambda d: d["robustness"]["conditions"].update({"no good": ["snatch"]}), "conditions.no good must be letters"),
    (lambda d: d["importance"].update(policy="nobody"), "importance.policy"),
    (lambda d: d["importance"].update(noise_sigma=0.0), "noise_sigma"),
    (lambda d: d["importance"].update(max_steps=-1), "max_steps"),
    (lambda d: d["importance"].update(sigma=0.1), "unknown key 'sigma'"),
    (lambda d: d.update(task="open-drawer"), "task"),
    (lambda d: d["collect"].update(perturb=["reposition"]), "collect.perturb"),
    (lambda d: d["collect"].update(perturb=["snatch"], perturb_fraction=0.0), "perturb_fraction must be in (0, 1]"),
    (lambda d: d["collect"].update(perturb="snatch"), "collect.perturb must be"),
])
def test_impossible_values_name_the_field(edit, field):
    doc = mini_doc()
    edit(doc)
    assert field in _err(doc)


def test_a_modality_restricted_to_one_camera_parses():
    doc = mini_doc()
    doc["policy"] = [p for p in doc["policy"] if p["kind"] != "joint"]  # a joint rgb policy cannot start from it
    doc["train"][0]["modality"] = "rgb:rgb_left"
    assert parse_recipe(doc, "mini.toml").train[0].modality == "rgb:rgb_left"
    doc["train"][0]["modality"] = "rgb:rgb_left;rgb_right"
    parse_recipe(doc, "mini.toml")


def test_a_step_section_is_the_recipe_entry_it_runs():
    """A step's section is its recipe entry, every field: changing any one (here collect.perturb and a
    policy's gate_dead_camera) changes that step's key and no other, and the step runs the entry itself."""
    from consensus_cli.experiments.pipeline import build_steps
    from consensus_cli.experiments.recipe import section_hash

    def keys(doc):
        steps = build_steps(parse_recipe(doc, "mini"))
        return {s.id: section_hash(s.section) for s in steps}, {s.id: s for s in steps}

    plain, _ = keys(mini_doc())
    doc = mini_doc()
    doc["collect"].update(perturb=["snatch"], perturb_fraction=0.5)
    rec, steps = keys(doc)
    assert [k for k in plain if plain[k] != rec[k]] == ["collect"]
    assert steps["collect"].kwargs["spec"].perturb == ["snatch"] and steps["collect"].kwargs["spec"].perturb_fraction == 0.5
    doc = mini_doc()
    doc["policy"][2]["gate_silent"] = doc["policy"][2]["gate_dead_camera"] = True
    dead, steps = keys(doc)
    assert sorted(k for k in plain if plain[k] != dead[k]) == ["compose:learned", "router:learned"]
    assert steps["router:learned"].kwargs["spec"].silence_gate().dead_camera is True
    assert steps["compose:learned"].kwargs["spec"] is steps["router:learned"].kwargs["spec"]


def _statuses(out: Path) -> dict[str, str]:
    return json.loads((out / "steps.json").read_text())["last_run"]


def test_mini_recipe_end_to_end_resumes_and_reruns_only_dependents(tmp_path, one_thread):
    runner = CliRunner()
    out = tmp_path / "run"
    res = runner.invoke(app, ["run", str(MINI), "--out", str(out)])
    assert res.exit_code == 0, res.output
    report = (out / "report.md").read_text()
    for name in ("rgb_only", "equal", "learned", "tuned"):
        r = json.loads((out / "results" / f"{name}.json").read_text())
        assert r["episodes"] == 2 and r["seeds"] == [1000, 1002] and r["parameters"] > 0
        assert f"results/{name}.json" in report
    assert (out / "results" / "robustness" / "equal__occluded.json").is_file()
    learned = json.loads((out / "policies" / "learned.json").read_text())
    assert learned["prior"]["path"] == "../experts/state.st" and "state prior divided out" in report
    assert "fine-tuned from the separately trained rgb + tactile experts" in report
    assert learned["gate_silent"] is True and "silent experts gated out" in report
    assert (out / "plots" / "success.png").read_bytes()[:4] == b"\x89PNG"
    assert "| method |" in report and "| condition |" in report and "**total**" in report
    assert "## Targets" in report and "equal weights above RGB only" in report
    wall = next(line for line in report.splitlines() if line.startswith("| the miniature recipe finishes"))
    assert "min | <= 30 min | yes |" in wall, wall  # every step ran: the wall-time target is measured
    first = _statuses(out)
    assert first["collect"] == "ran" and first["report"] == "ran"

    # unchanged: every step is skipped (importance may be 'unavailable' while its module is missing)
    res = runner.invoke(app, ["run", str(MINI), "--out", str(out)])
    assert res.exit_code == 0, res.output
    again = _statuses(out)
    assert {s for k, s in again.items() if k != "importance"} == {"skipped"}, again

    # change one policy's weights: that policy's manifest, its evaluations and the report re-run
    changed = tmp_path / "mini.toml"
    changed.write_text(MINI.read_text().replace("weights = [0.5, 0.5]", "weights = [0.7, 0.3]"))
    from consensus_cli.experiments.pipeline import plan_recipe

    plan = {p.id: p for p in plan_recipe(load_recipe(changed), out)[0]}  # what --plan says beforehand
    assert plan["compose:equal"].reason == "its recipe section changed"
    assert plan["eval:equal"].reason == "an earlier step rewrites policies/equal.json"
    planned_runs = {k for k, p in plan.items() if p.state == "run"}
    res = runner.invoke(app, ["run", str(changed), "--out", str(out)])
    assert res.exit_code == 0, res.output
    st = _statuses(out)
    ran = {k for k, s in st.items() if s == "ran"}
    dependents = {"compose:equal", "eval:equal", "robust:equal:occluded", "report"}
    assert dependents <= ran <= dependents | {"importance"}, st
    assert planned_runs == ran, (planned_runs, ran)
    assert {p.state for p in plan_recipe(load_recipe(changed), out)[0]} == {"up to date"}
    (out / "results" / "rgb_only.json").unlink()
    plan = {p.id: p for p in plan_recipe(load_recipe(changed), out)[0]}
    assert plan["eval:rgb_only"].reason == "output results/rgb_only.json is missing"
    assert {k for k, p in plan.items() if p.state == "run"} == {"eval:rgb_only", "report"}
    assert st["collect"] == st["train:rgb"] == st["router:learned"] == "skipped"
    m = json.loads((out / "policies" / "equal.json").read_text())
    assert m["weights"]["values"] == pytest.approx([0.7, 0.3])

    # a step name that does not exist is a one-line error
    res = runner.invoke(app, ["run", str(MINI), "--out", str(out), "--only", "train:lidar"])
    assert res.exit_code == 2 and "train:lidar" in res.output


PUZZLE_MINI = """
name = "puzzle_mini"
task = "puzzle-insertion"
workers = 1

[collect]
episodes = 2
seed = 0

[[train]]
name = "rgb"
modality = "rgb"
K = 1
size = "tiny"
steps = 6
batch_size = 4

[[train]]
name = "tactile"
modality = "tactile"
K = 1
size = "tiny"
steps = 6
batch_size = 4

[[policy]]
name = "rgb_only"
kind = "expert"
expert = "rgb"

[[policy]]
name = "equal"
kind = "manual"
experts = ["rgb", "tactile"]
weights = [0.5, 0.5]

[evaluate]
episodes = 1
seed = 1000
sampler = "ddim"
sampler_steps = 2
env = { time_limit_s = 1.0 }

[robustness]
policies = ["equal"]
[robustness.conditions]
snatch = ["snatch"]

[importance]
policy = "equal"
episodes = 1
draws = 1
stride = 4
max_steps = 8
"""


def test_recipe_runs_on_another_task(tmp_path, one_thread):
    """The pipeline is generic over tasks: the puzzle's own sub-tasks reach the results and the report."""
    recipe = tmp_path / "puzzle_mini.toml"
    recipe.write_text(PUZZLE_MINI)
    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["run", str(recipe), "--out", str(out)])
    assert res.exit_code == 0, res.output
    r = json.loads((out / "results" / "equal.json").read_text())
    assert r["task"] == "puzzle_insertion" and r["time_limit_s"] == pytest.approx(1.0)
    assert list(r["subtask_rates"]) == ["touched", "goat_picked", "goat_placed", "goat_inserted", "cow_picked",
                                        "cow_placed", "cow_inserted"]
    assert (out / "results" / "robustness" / "equal__snatch.json").is_file()
    report = (out / "report.md").read_text()
    assert "goat_inserted" in report and "puzzle_insertion" in report


def test_interrupted_training_step_resumes_from_its_own_state_only(split_data, tmp_path, one_thread):
    """A training step cut off part way continues from its saved state and ends where an uninterrupted run
    ends; a state left by another section (key mismatch) is discarded and the step starts over."""
    import dataclasses
    import shutil

    import torch

    from consensus_cli.experiments.pipeline import DATA, _train, train_config
    from consensus_cli.experiments.recipe import TrainSpec
    from consensus_cli.policy.expert_file import load_expert
    from consensus_cli.training.train_expert import train_expert

    kw = dict(spec=TrainSpec(name="x", modality="features:features_a", steps=20, K=1, size="tiny", batch_size=16,
                             lr=1e-3))

    def run_folder(name):
        out = tmp_path / name
        (out / "data").mkdir(parents=True)
        shutil.copy(split_data, out / DATA)
        return out

    full = run_folder("full")
    assert _train(full, **kw, resume_key="k")["resumed"] is False
    for name, key, resumed in (("cut", "k", True), ("stale", "other", False)):
        out = run_folder(name)
        path = out / "experts" / "x.st"
        cfg = dataclasses.replace(train_config(kw["spec"]), stop_after=10)  # interrupted after 10 of 20 steps
        train_expert(out / DATA, "features:features_a", path, size="tiny", num_subpolicies=1, train_cfg=cfg,
                     show_progress=False)
        (out / "experts" / "x.st.state.key").write_text("k")
        assert _train(out, **kw, resume_key=key)["resumed"] is resumed
        assert not (out / "experts" / "x.st.state").exists() and not (out / "experts" / "x.st.state.key").exists()
        a, b = load_expert(full / "experts" / "x.st").expert, load_expert(path).expert
        for (k, v1), v2 in zip(a.state_dict().items(), b.state_dict().values()):
            torch.testing.assert_close(v2, v1, atol=1e-6, rtol=0, msg=k)


def test_interrupted_joint_training_step_resumes(split_data, tmp_path, one_thread):
    """The same for joint training: cut after 10 of 20 steps, the step resumes and ends at the weights of an
    uninterrupted run."""
    import dataclasses
    import shutil

    import torch

    from consensus_cli.diffusion import SamplerConfig
    from consensus_cli.experiments.pipeline import DATA, _joint, train_config
    from consensus_cli.experiments.recipe import PolicySpec
    from consensus_cli.policy.expert_file import load_expert
    from consensus_cli.training.train_composed import train_joint

    mods = ["features:features_a", "features:features_b"]
    kw = dict(spec=PolicySpec(name="j", kind="joint", modalities=mods, size="tiny", K=1, steps=20, batch_size=16,
                              lr=1e-3), sampler=dict(kind="ddim", steps=4))
    outs = {}
    for name in ("full", "cut"):
        out = outs[name] = tmp_path / name
        (out / "data").mkdir(parents=True)
        shutil.copy(split_data, out / DATA)
    assert _joint(outs["full"], **kw, resume_key="k")["resumed"] is False
    d = outs["cut"] / "policies" / "j"
    train_joint(outs["cut"] / DATA, mods, d, size="tiny", num_subpolicies=1, sampler=SamplerConfig("ddim", 4),
                train_cfg=dataclasses.replace(train_config(kw["spec"]), stop_after=10), show_progress=False)
    (d / "train.state.key").write_text("k")
    assert _joint(outs["cut"], **kw, resume_key="k")["resumed"] is True
    assert not (d / "train.state").exists() and not (d / "train.state.key").exists()
    for stem in ("features_a", "features_b"):
        a = load_expert(outs["full"] / "policies" / "j" / f"{stem}.st").expert
        b = load_expert(d / f"{stem}.st").expert
        for (k, v1), v2 in zip(a.state_dict().items(), b.state_dict().values()):
            torch.testing.assert_close(v2, v1, atol=1e-6, rtol=0, msg=k)




def test_a_training_alone_gets_the_threads_it_gets_beside_others(tmp_path, monkeypatch):
    """A CPU training's weights depend on its torch thread count, so the runner gives every training of a recipe
    the same count (its cores shared by the recipe's workers), whether it runs beside others or alone (--only,
    the last of a stage, a resumed one): measured, 1 and 2 threads trained the same expert to different weights."""
    import torch

    from consensus_cli.experiments import pipeline
    from consensus_cli.experiments.recipe import load_recipe
    from consensus_cli.procs import machine_cpus

    seen = []
    monkeypatch.setattr(pipeline, "_train", lambda out, **kw: seen.append(torch.get_num_threads()) or {})
    path = tmp_path / "r.toml"
    path.write_text(MINI.read_text().replace("workers = 1", "workers = 2"))
    recipe, out = load_recipe(path), tmp_path / "run"
    (out / "data").mkdir(parents=True)
    (out / "data" / "demos.h5").write_bytes(b"placeholder")  # the step's input must exist; the stub reads nothing
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        pipeline.run_recipe(recipe, out, only=["train:tactile"], log=lambda m: None)
        assert torch.get_num_threads() == 2  # the runner's own count is restored
    finally:
        torch.set_num_threads(before)
    assert seen == [pipeline.training_threads(recipe)] == [max(1, machine_cpus() // 2)]


def test_parallel_trainings_are_recorded_and_grouped(tmp_path, one_thread):
    """Trainings in worker processes are each recorded as they finish; joint trainings and routers, which read
    only the data and the experts, share a pool, and the report counts a group's wall time once."""
    from consensus_cli.experiments.pipeline import run_recipe
    from consensus_cli.experiments.recipe import load_recipe

    path = tmp_path / "r.toml"
    path.write_text(MINI.read_text().replace("workers = 1", "workers = 2"))  # trainings in worker processes
    recipe, out = load_recipe(path), tmp_path / "run"
    quiet = dict(log=lambda msg: None)
    ledger_path = out / "steps.json"
    got = {o.id: o.status for o in run_recipe(recipe, out, only=["collect", "train"], **quiet)}
    assert {k for k, v in got.items() if v == "ran"} == {"collect", "train:rgb", "train:tactile", "train:state"}
    entries = json.loads(ledger_path.read_text())["steps"]
    assert entries["train:rgb"]["group"] == entries["train:tactile"]["group"] == entries["train:state"]["group"]
    assert entries["train:tactile"]["info"]["steps"] == 20
    assert {o.id: o.status for o in run_recipe(recipe, out, only=["train"], **quiet)}["train:tactile"] == "skipped"

    # joint trainings and routers read only the experts: one pool runs them together
    got = {o.id: o.status for o in run_recipe(recipe, out, only=["joint", "router"], **quiet)}
    assert got["joint:tuned"] == got["router:learned"] == "ran"
    entries = json.loads(ledger_path.read_text())["steps"]
    assert entries["joint:tuned"]["group"] == entries["router:learned"]["group"]
    assert entries["joint:tuned"]["group"].startswith("joint+router x2")
