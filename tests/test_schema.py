"""One schema per file kind, checked on every read before any field is used (issue 34, "schemas"): each case
a hostile-user review found, at the level a user meets it (the CLI where the file is a CLI input)."""

import json

import pytest
import torch
from typer.testing import CliRunner

from conftest import one_line_error, rewrite_meta, write_tiny_experts

from consensus_cli.cli.app import app
from consensus_cli.errors import ConsensusError
from consensus_cli.schema import Float, Int, List, Obj, Str, Tagged, UnknownFieldWarning, validate

runner = CliRunner()


def run(*args):
    res = runner.invoke(app, [str(a) for a in args])
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    return res


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A tiny dataset, two untrained tiny features experts on its stats (saved by the real writer), their
    manifest and a router: the files every case below damages one field of."""
    from consensus_cli.policy.manifest import write_manifest
    from consensus_cli.policy.router import Router, save_router

    experts = write_tiny_experts(d := tmp_path_factory.mktemp("schema"))
    data = d / "demos.h5"
    write_manifest(d / "policy.json", experts, weights=[0.5, 0.5])
    router = Router([e.expert.embedding_dim for e in experts], [1, 1], hidden=8)
    save_router(d / "r.router.st", router, experts)
    return {"dir": d, "data": data, "a": d / "a.st", "b": d / "b.st", "manifest": d / "policy.json",
            "router": d / "r.router.st"}


def bad_manifest(files, name, edit):
    m = json.loads(files["manifest"].read_text())
    edit(m)
    p = files["dir"] / name
    p.write_text(json.dumps(m))
    return p


# --- the checker itself -----------------------------------------------------------------------------
def test_checker_names_the_field_path_and_the_fix():
    spec = Obj({"experts": List(Obj({"path": Str(), "sha256": Str()}, required=("path", "sha256")), 1, 4),
                "w": Tagged("mode", {"manual": Obj({"mode": Str(), "values": List(Float(0.0))})})},
               required=("experts",))
    ok = {"experts": [{"path": "a", "sha256": "x"}], "w": {"mode": "manual", "values": [1]}}
    assert validate(ok, spec)["w"]["values"] == [1.0]  # an integer given for a number is a float
    cases = [({"experts": [{"path": "a", "sha256": "x"}, {"path": "b"}]}, "experts[1].sha256 is missing"),
             ({"experts": ["a.st"]}, "experts[0] must be an object, got 'a.st'"),
             ({"experts": [{"path": "a", "sha256": "x"}] * 5}, "experts has 5 entries, at most 4 allowed"),
             ({**ok, "w": {"mode": "manual", "values": ["0.5"]}}, "w.values[0] must be a number"),
             ({**ok, "w": {"mode": "manual", "values": [float("nan")]}}, "w.values[0] must be a finite number"),
             ({**ok, "w": {"mode": "manual", "values": [-1]}}, "w.values[0] must be >= 0"),
             ({**ok, "w": {"mode": "magic"}}, "w.mode must be one of manual"),
             ({**ok, "w": None}, "w must be an object, got None")]
    for value, want in cases:
        with pytest.raises(ConsensusError) as e:
            validate(value, spec, source="manifest 'p.json'", fix="recompose it")
        msg = str(e.value)
        assert msg.startswith("manifest 'p.json': ") and want in msg and msg.endswith("; recompose it"), msg
    with pytest.raises(ConsensusError, match="n must be an integer, got True"):
        validate({"n": True}, Obj({"n": Int()}))  # JSON true is no integer
    with pytest.raises(ConsensusError, match=": unknown key 'x'"):
        validate({"x": 1}, Obj({"n": Int()}))
    with pytest.warns(UnknownFieldWarning, match="x: unknown field ignored"):
        assert validate({"x": 1}, Obj({"n": Int()}, unknown="warn")) == {"x": 1}


# --- manifests: consensus inspect / rollout ---------------------------------------------------------
MANIFEST_CASES = [
    ("version_abc", lambda m: m.update(format_version="abc"), "format_version must be an integer"),
    ("version_null", lambda m: m.update(format_version=None), "format_version must be an integer"),
    ("no_path", lambda m: m["experts"][1].pop("path"), "experts[1].path is missing"),
    ("no_sha", lambda m: m["experts"][1].pop("sha256"), "experts[1].sha256 is missing"),
    ("str_experts", lambda m: m.update(experts=["a.st", "b.st"]), "experts[0] must be an object"),
    ("str_weights", lambda m: m["weights"].update(values=["0.5", "0.5"]), "weights.values[0] must be a number"),
    ("null_weights", lambda m: m.update(weights=None), "weights must be an object"),
    ("null_values", lambda m: m["weights"].update(values=None), "weights.values must be a list"),
    ("str_stats", lambda m: m.update(action_stats="demos.h5"), "action_stats must be null or an object"),
    ("eight", lambda m: m.update(n_action_steps="eight"), "n_action_steps must be an integer, got 'eight'"),
    ("zero_steps", lambda m: m.update(n_action_steps=0), "n_action_steps must be >= 1, got 0"),
    ("many", lambda m: m.update(experts=m["experts"][:1] * 100_000), "experts has 100000 entries, at most 16"),
    ("sampler", lambda m: m["sampler"].update(steps=10 ** 9), "sampler.steps must be <= 1000"),
    ("one_weight", lambda m: m["weights"].update(values=[1.0]), "weights.values has 1 weights for 2 experts"),
]


@pytest.mark.parametrize("name, edit, msg", MANIFEST_CASES, ids=[c[0] for c in MANIFEST_CASES])
def test_bad_manifest_is_one_line_at_inspect_and_rollout(files, name, edit, msg):
    p = bad_manifest(files, f"{name}.json", edit)
    one_line_error(run("inspect", p), msg)
    if name in ("no_sha", "str_weights", "zero_steps"):  # the same check on the policy's way in
        one_line_error(run("rollout", p, "-n", "1", "--out", files["dir"] / "ro.json"), msg)


def test_manifest_fields_a_newer_consensus_may_add_are_warned_about_not_ignored_silently(files):
    p = bad_manifest(files, "newer.json", lambda m: m.update(health_check=True))
    from consensus_cli.policy.manifest import read_manifest

    with pytest.warns(UnknownFieldWarning, match=r"newer.json': health_check: unknown field ignored"):
        assert read_manifest(p)["n_action_steps"] == 8
    with pytest.warns(UnknownFieldWarning, match="health_check: unknown field ignored"):  # stderr, at the CLI
        assert run("inspect", p).exit_code == 0
    with pytest.raises(ConsensusError, match="sampler: unknown key 'temperature'"):  # what a sampler runs: refused
        read_manifest(bad_manifest(files, "temp.json", lambda m: m["sampler"].update(temperature=2.0)))
    one_line_error(run("inspect", bad_manifest(files, "v2.json", lambda m: m.update(format_version=2))),
                   "newer than this consensus")


# --- compose: the writer cannot write what the reader refuses -----------------------------------------
def test_compose_refuses_n_action_steps_outside_the_experts_range(files):
    out = files["dir"] / "far.json"
    for n in ("1000", "0"):
        one_line_error(run("compose", files["a"], files["b"], "--weights", "equal", "--n-action-steps", n,
                           "--out", out), f"--n-action-steps {n} is out of range: the experts")
        assert not out.exists()
    from consensus_cli.errors import ConsensusError
    from consensus_cli.training.compose import compose

    with pytest.raises(ConsensusError, match="^n_action_steps 1000 is out of range: the experts"):  # from Python
        compose([files["a"], files["b"]], out, weights="equal", n_action_steps=1000)
    one_line_error(run("compose", files["a"], files["b"], "--weights", "equal", "--sampler-steps", "100000",
                       "--out", out), "--sampler-steps 100000 is out of range")
    one_line_error(run("compose", *[files["a"]] * 17, "--weights", "equal", "--out", out), "at most 16")
    assert not out.exists()
    from consensus_cli.policy.expert_file import load_expert
    from consensus_cli.policy.manifest import write_manifest

    with pytest.raises(ConsensusError, match="1 to 15 actions"):  # every writer (train, pipeline) goes through it
        write_manifest(out, [load_expert(files["a"])], weights=[1.0], n_action_steps=16)
    assert not out.exists()


def test_compose_refuses_sizes_that_would_allocate_before_allocating(files):
    huge = rewrite_meta(files["a"], files["dir"] / "huge.st", lambda m: m["config"].update(down_dims=[200000, 200000]))
    one_line_error(run("compose", huge, files["b"], "--weights", "equal", "--out", files["dir"] / "h.json"),
                   "config.down_dims[0] must be <= 4096, got 200000")
    # within every bound, but not what the tensors hold: refused from the meta-device build, nothing allocated
    wide = rewrite_meta(files["a"], files["dir"] / "wide.st", lambda m: m["config"].update(down_dims=[32, 4096]))
    one_line_error(run("compose", wide, files["b"], "--weights", "equal", "--out", files["dir"] / "h.json"),
                   "tensors that do not fit its config")
    for edit, msg in [(lambda m: m["config"].update(n_action_steps="eight"), "config.n_action_steps must be an integer"),
                      (lambda m: m["config"].update(num_subpolicies=0), "config.num_subpolicies must be >= 1"),
                      (lambda m: m["config"].update(horizon=15), "config.horizon 15 is not divisible"),
                      (lambda m: m["config"].update(wings=2), "config: unknown key 'wings'"),
                      (lambda m: m["obs_shapes"].update(features_a=[100000, 100000]), "features_a[0] must be <= 4096"),
                      (lambda m: m["obs_shapes"].update(features_a=[4096, 4096]), "elements per step, at most"),
                      (lambda m: m.update(format_version="abc"), "format_version must be an integer"),
                      (lambda m: m.pop("schedule"), "schedule is missing")]:
        bad = rewrite_meta(files["a"], files["dir"] / "bad.st", edit)
        one_line_error(run("compose", bad, files["b"], "--weights", "equal", "--out", files["dir"] / "h.json"), msg)
        one_line_error(run("inspect", bad), msg)


# --- expert files: offline-eval, rollout ---------------------------------------------------------------
def test_non_finite_weights_are_refused_on_load(files):
    def poison(ts):
        k = next(k for k in ts if k.endswith("weight") and ts[k].is_floating_point())
        ts[k] = ts[k].clone()
        ts[k].view(-1)[0] = float("nan")

    nan = rewrite_meta(files["a"], files["dir"] / "nan.st", tensors=poison)
    one_line_error(run("offline-eval", nan, "--data", files["data"], "--windows", "4"), "holds non-finite values")
    one_line_error(run("rollout", nan, "-n", "1", "--out", files["dir"] / "ro.json"), "holds non-finite values")

    def inf_stats(ts):
        ts["normalizers.actions.max"] = torch.full_like(ts["normalizers.actions.max"], float("inf"))

    one_line_error(run("offline-eval", rewrite_meta(files["a"], files["dir"] / "inf.st", tensors=inf_stats),
                       "--data", files["data"], "--windows", "4"), "normalizers.actions.max holds non-finite")


def test_schedule_fields_are_bounded_at_offline_eval(files):
    for edit, msg in [(lambda m: m["schedule"].update(num_train_steps=0), "schedule.num_train_steps must be >= 1, got 0"),
                      (lambda m: m["schedule"].update(num_train_steps=10 ** 9), "schedule.num_train_steps must be <= 1000"),
                      (lambda m: m["schedule"].update(clip_range=float("nan")), "schedule.clip_range must be a finite"),
                      (lambda m: m["schedule"].update(beta_schedule="cosine"), "schedule.beta_schedule must be one of")]:
        bad = rewrite_meta(files["a"], files["dir"] / "sched.st", edit)
        one_line_error(run("offline-eval", bad, "--data", files["data"], "--windows", "4"), msg)
    res = run("offline-eval", files["a"], "--data", files["data"], "--windows", "4")  # the good file still evaluates
    assert res.exit_code == 0, res.output


# --- router files ---------------------------------------------------------------------------------------
def test_bad_router_metadata_is_one_line_at_inspect_and_compose(files):
    for edit, msg in [(lambda m: m.update(experts=["a.st", "b.st"]), "experts[0] must be an object"),
                      (lambda m: m["experts"][0].pop("sha256"), "experts[0].sha256 is missing"),
                      (lambda m: m["router_config"].update(hidden=10 ** 8), "router_config.hidden must be <= 4096"),
                      (lambda m: m["router_config"].update(embedding_dims=[8]), "has 1 entries for 2 experts"),
                      (lambda m: m.update(variant="magic"), "variant must be one of modality")]:
        bad = rewrite_meta(files["router"], files["dir"] / "bad.router.st", edit)
        one_line_error(run("inspect", bad), msg)
        one_line_error(run("compose", files["a"], files["b"], "--router", bad, "--out", files["dir"] / "r.json"), msg)

    def poison(ts):
        ts["mlp.0.weight"] = torch.full_like(ts["mlp.0.weight"], float("nan"))

    nan = rewrite_meta(files["router"], files["dir"] / "nan.router.st", tensors=poison)
    one_line_error(run("compose", files["a"], files["b"], "--router", nan, "--out", files["dir"] / "r.json"),
                   "holds non-finite values")
    res = run("compose", files["a"], files["b"], "--router", files["router"], "--out", files["dir"] / "r.json")
    assert res.exit_code == 0, res.output


# --- recipes ----------------------------------------------------------------------------------------------
def test_recipe_sizes_are_bounded_at_run(tmp_path):
    from consensus_cli.experiments.recipe import MAX_EPISODES

    text = (__import__("consensus_cli").__path__[0] + "/recipes/quickstart.toml")
    text = open(text).read()
    for old, new, msg in [("sampler_steps = 8", "sampler_steps = 100000", "evaluate.sampler_steps must be <= 1000"),
                          ("steps = 300", "steps = 100000000000", "train[0].steps must be <= 10000000"),
                          ("steps = 300", "steps = nan", "train[0].steps must be an integer, got nan"),
                          ("batch_size = 16", "batch_size = 0", "train[0].batch_size must be >= 1, got 0"),
                          ("n_action_steps = 8", "n_action_steps = 0", "evaluate.n_action_steps must be >= 1")]:
        assert old in text
        p = tmp_path / "bad.toml"
        p.write_text(text.replace(old, new, 1))
        one_line_error(run("run", p, "--out", tmp_path / "run", "--plan"), msg)
    assert MAX_EPISODES >= 1000  # the paper's evaluations fit
