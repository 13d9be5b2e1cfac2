"""Bad input gets one clear line and a non-zero exit, never a traceback; nothing written is damaged."""

import numpy as np
import pytest
from safetensors.numpy import save_file
from typer.testing import CliRunner

from conftest import one_line_error

from consensus_cli.cli.app import app
from consensus_cli.data.synthetic import SyntheticConfig, write_synthetic

runner = CliRunner()


def run(*args):
    res = runner.invoke(app, [str(a) for a in args])
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    return res




@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    p = tmp_path_factory.mktemp("cli") / "demos.h5"
    write_synthetic(p, SyntheticConfig(sources={"features_a": "a", "tactile_left": "b"}, n_demos=6, length=20))
    return p


@pytest.fixture(scope="module")
def tiny_expert(tiny_data):
    out = tiny_data.parent / "feat.st"
    res = run("train-expert", "--modality", "features", "--data", tiny_data, "--out", out, "--size", "tiny",
              "--steps", "2", "--batch-size", "4", "-K", "1", "--quiet")
    assert res.exit_code == 0, res.output
    assert f"kept {out}.state" in " ".join(res.output.split()), "the leftover training state is named"
    return out


def test_help_lists_every_command_and_version():
    res = run("--help")
    for cmd in ("train-expert", "inspect", "compose", "train", "collect", "render", "rollout", "importance", "run", "bench"):
        assert cmd in res.output
    assert run("--version").output.strip().startswith("consensus ")


def test_help_shows_defaults_written_in_brackets():
    """Help text is rich markup: an unescaped '[default: ...]' would vanish from --help."""
    for cmd, shown in (("train-expert", "[default: 600 unless"), ("train-expert", "[default: all]"),
                       ("importance", "[default: the experts'"), ("train", "[default: 600 unless")):
        assert shown in " ".join(run(cmd, "--help").output.replace("│", " ").split()), cmd


def test_unknown_modality(tiny_data):
    one_line_error(run("train-expert", "--modality", "audio", "--data", tiny_data), "unknown modality 'audio'")


def test_dataset_missing_the_modality_key(tiny_data):
    one_line_error(run("train-expert", "--modality", "rgb", "--data", tiny_data), "has no 'rgb' observation")


def test_unknown_robot_state_field(tiny_data):
    one_line_error(run("train-expert", "--modality", "features", "--data", tiny_data, "--state-fields", "width"),
                   "unknown robot-state fields ['width']")


def test_missing_and_foreign_dataset(tmp_path):
    one_line_error(run("train-expert", "--modality", "tactile", "--data", tmp_path / "nope.h5"), "does not exist")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5 at all")
    one_line_error(run("train-expert", "--modality", "tactile", "--data", tmp_path / "junk.h5"), "not a readable HDF5")


def test_observation_of_the_wrong_shape(tiny_expert, tmp_path):
    """An expert fed a dataset whose features have another size is refused, not silently broadcast."""
    from consensus_cli.errors import ConsensusError
    from consensus_cli.policy.composed import load_policy

    policy = load_policy(tiny_expert)
    bad = {"features_a": np.zeros((2, 7), np.float32), "robot_state": np.zeros((2, 16), np.float32)}
    with pytest.raises(ConsensusError, match="has shape \\(7,\\) per step, expected \\(16,\\)"):
        policy.predict_chunk(bad)


def test_truncated_and_foreign_expert_files(tiny_expert, tmp_path):
    data = tiny_expert.read_bytes()
    cut = tmp_path / "cut.st"
    cut.write_bytes(data[: len(data) // 2])
    one_line_error(run("inspect", cut), "not a readable safetensors")
    one_line_error(run("compose", cut, tiny_expert, "--weights", "0.5,0.5", "--out", tmp_path / "p.json"),
                   "not a readable safetensors")
    foreign = tmp_path / "foreign.st"
    save_file({"w": np.zeros(3, np.float32)}, str(foreign))
    one_line_error(run("compose", foreign, "--weights", "1", "--out", tmp_path / "p.json"), "no consensus metadata")
    assert not (tmp_path / "p.json").exists()


def test_impossible_options(tiny_expert, tmp_path):
    one_line_error(run("compose", tiny_expert, "--weights", "0.5,0.5", "--out", tmp_path / "p.json"), "2 weights for 1 experts")
    one_line_error(run("compose", tiny_expert, "--weights", "-1", "--out", tmp_path / "p.json"), "non-negative")
    one_line_error(run("compose", tiny_expert, "--out", tmp_path / "p.json"), "exactly one of --weights")
    bad = run("compose", tiny_expert, "--weights", "1", "--sampler", "euler", "--out", tmp_path / "p.json")
    assert bad.exit_code == 2 and "'euler' is not one of 'ddpm', 'ddim'" in " ".join(bad.output.replace("│", " ").split())
    one_line_error(run("compose", tiny_expert, tiny_expert, "--weights", "0.5,0.5", "--prior", tiny_expert,
                       "--out", tmp_path / "p.json"), "a prior must be a state expert")
    one_line_error(run("compose", tiny_expert, "--weights", "1", "--prior", tiny_expert, "--prior-strength", "2",
                       "--out", tmp_path / "p.json"), "prior strength must be in [0, 1]")
    assert not (tmp_path / "p.json").exists()


def test_failed_training_leaves_the_existing_expert_untouched(tiny_expert, tiny_data):
    before = tiny_expert.read_bytes()
    one_line_error(run("train-expert", "--modality", "features", "--data", tiny_data, "--out", tiny_expert,
                       "--steps", "0", "--force"), "--steps must be >= 1, got 0")
    assert tiny_expert.read_bytes() == before


@pytest.mark.parametrize("fusion", ["concat", "moe"])
def test_fusion_baselines_are_ordinary_expert_files(tiny_data, tmp_path, fusion):
    from consensus_cli.policy.composed import load_policy

    out = tmp_path / f"{fusion}.st"
    res = run("train-expert", "--modality", "features+tactile", "--fusion", fusion, "--data", tiny_data, "--out", out,
              "--size", "tiny", "--steps", "2", "--batch-size", "4", "--quiet")
    assert res.exit_code == 0, res.output
    policy = load_policy(out)
    assert policy.experts[0].cfg.fusion == fusion and len(policy.experts[0].subpolicies) == 1
    assert set(policy.obs_keys) == {"features_a", "tactile_left", "robot_state"}
    obs = {"features_a": np.zeros((2, 16), np.float32), "tactile_left": np.zeros((2, 12, 32), np.float32),
           "robot_state": np.zeros((2, 16), np.float32)}
    assert policy.predict_chunk(obs).actions.shape == (1, 16, 10)
    if fusion == "moe":  # a soft gate over the two modality features
        gate = policy.experts[0].subpolicies[0].last_gate
        assert gate.shape == (1, 2) and abs(float(gate.sum()) - 1) < 1e-5
    one_line_error(run("train-expert", "--modality", "features+tactile", "--data", tiny_data, "--out", out, "--force"),
                   "--fusion must be concat or moe exactly when the modality joins several with '+'")


def test_train_expert_checks_its_options_with_their_flags_before_reading_data(tmp_path):
    """One check of an expert training's options (training/train_expert.ExpertOptions) for the CLI and recipes:
    here it names the flags, before any file is read (the dataset does not exist)."""
    missing = tmp_path / "none.h5"
    for args, msg in [(("--modality", "tactile", "--camera-dropout", "0.2"), "--camera-dropout drops cameras, but "
                        "modality 'tactile' reads none"),
                      (("--modality", "rgb", "--tactile-noise", "0.1"), "--tactile-noise adds noise to tactile pads"),
                      (("--modality", "rgb", "-K", "0"), "--subpolicies must be >= 1"),
                      (("--modality", "sonar",), "--modality: unknown modality 'sonar'"),
                      (("--modality", "rgb", "--state-fields", "width"), "--state-fields: unknown robot-state fields"),
                      (("--modality", "rgb", "--steps", "0"), "--steps must be >= 1, got 0"),
                      # the bounds of TrainConfig.check, the same a recipe's [[train]] entry gets (test_schema)
                      (("--modality", "rgb", "--steps", "100000000000"), "--steps must be <= 10000000"),
                      (("--modality", "rgb", "--noise-draws", "1000"), "--noise-draws must be <= 64")]:
        one_line_error(run("train-expert", *args, "--data", missing, "--out", tmp_path / "x.st"), msg)
    assert not (tmp_path / "x.st").exists()


def test_existing_outputs_are_refused_without_force(tiny_expert, tiny_data, tmp_path):
    """Every command that writes a file refuses to replace one silently; --force replaces it."""
    taken = tmp_path / "taken"
    taken.write_text("keep me")
    imp = tmp_path / "imp"
    imp.mkdir()
    (imp / "importance.json").write_text("{}")
    hint = "already exists: pass --force"
    for args in (["collect", "-n", "1", "-o", taken], ["render", "-o", taken],
                 ["train-expert", "-m", "features", "--data", tiny_data, "-o", taken],
                 ["compose", tiny_expert, "--weights", "1", "-o", taken],
                 ["rollout", "scripted", "-n", "1", "-o", taken],
                 ["rollout", "scripted", "-n", "1", "-o", tmp_path / "r.json", "--video", taken],
                 ["importance", tiny_expert, "-o", imp], ["offline-eval", tiny_expert, "--data", tiny_data, "-o", taken],
                 ["modality-probe", tiny_data, "-o", taken], ["compare", taken, "-o", taken],
                 ["bench", "-o", taken], ["merge", taken, "-o", taken]):
        one_line_error(run(*args), hint)
    assert taken.read_text() == "keep me" and not (tmp_path / "r.json").exists()
    one_line_error(run("train-expert", "-m", "features", "--data", tiny_data, "-o", taken), "pass --force (or --resume)")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "policy.json").write_text("{}")
    one_line_error(run("train", "--modalities", "features", "--data", tiny_data, "-o", run_dir), "pass --force (or --resume)")
    res = run("compose", tiny_expert, "--weights", "1", "-o", taken, "--force")
    assert res.exit_code == 0, res.output
    assert '"experts"' in taken.read_text()


def test_unusable_output_places_are_one_line(tiny_expert, tmp_path, monkeypatch):
    (tmp_path / "file").write_text("x")
    (tmp_path / "loop").symlink_to(tmp_path / "loop")
    one_line_error(run("compose", tiny_expert, "--weights", "1", "-o", tmp_path), "is a folder: give a file name")
    one_line_error(run("collect", "-o", tmp_path, "--force"), "is a folder: give a file name for the dataset")
    one_line_error(run("compose", tiny_expert, "--weights", "1", "-o", tmp_path / "file" / "p.json"),
                   f"'{tmp_path / 'file'}' is a file, so no folder can be made there")
    one_line_error(run("compose", tiny_expert, "--weights", "1", "-o", tmp_path / "loop"), "is a symbolic link loop")
    one_line_error(run("importance", tiny_expert, "-o", tmp_path / "file"), "is a file, not a folder")
    one_line_error(run("run", "recipes/mini.toml", "-o", tmp_path / "file"), "is a file, not a folder")
    import consensus_cli.fileio as fileio

    real = fileio.os.access
    locked = tmp_path / "locked"
    locked.mkdir()
    monkeypatch.setattr(fileio.os, "access", lambda p, mode: False if str(p) == str(locked) else real(p, mode))
    one_line_error(run("compose", tiny_expert, "--weights", "1", "-o", locked / "new" / "p.json"),
                   f"cannot write in '{locked}' (to make '{locked / 'new'}'): permission denied")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "locked", "loop"] and not list(locked.iterdir())


def test_unusable_inputs_say_what_is_wrong(tiny_expert, tiny_data, tmp_path, monkeypatch):
    """Not "does not exist" for everything: a folder, a symlink loop, a broken link, an unreadable file."""
    (tmp_path / "loop").symlink_to(tmp_path / "loop")
    (tmp_path / "broken").symlink_to(tmp_path / "gone.h5")
    out = ("-o", tmp_path / "x.st")
    for data, msg in ((tmp_path, "is a folder, not a file"), (tmp_path / "loop", "is a symbolic link loop"),
                      (tmp_path / "broken", f"is a broken symbolic link (to '{tmp_path / 'gone.h5'}')"),
                      (tmp_path / "none.h5", "does not exist")):
        one_line_error(run("train-expert", "-m", "features", "--data", data, *out), f"--data '{data}' {msg}")
    one_line_error(run("inspect", tmp_path), "is a folder, not a file")
    one_line_error(run("compose", tmp_path / "loop", "--weights", "1", "-o", tmp_path / "p.json"), "symbolic link loop")
    one_line_error(run("rollout", tmp_path, "-o", tmp_path / "r.json"), "is a folder, not a file")
    one_line_error(run("run", tmp_path, "-o", tmp_path / "run"), f"recipe '{tmp_path}' is a folder")
    import consensus_cli.fileio as fileio

    real = fileio.os.access
    monkeypatch.setattr(fileio.os, "access", lambda p, mode: False if str(p) == str(tiny_expert) else real(p, mode))
    one_line_error(run("rollout", tiny_expert, "-o", tmp_path / "r.json"), "is not readable by this user")
    assert not (tmp_path / "x.st").exists() and not (tmp_path / "run").exists() and not (tmp_path / "r.json").exists()


def test_library_errors_name_the_parameter_and_the_commands_their_flags(tmp_path):
    """A check that the library makes names the Python parameter (or field) when called from Python; the command
    that calls it passes its flags' spelling (cli.common.flag), so its line names the flag."""
    from consensus_cli.data.dataset import DemoDataset
    from consensus_cli.errors import ConsensusError
    from consensus_cli.evaluation.modality_probe import ProbeConfig
    from consensus_cli.evaluation.offline import offline_action_error
    from consensus_cli.sim.collect import collect_demos
    from consensus_cli.sim.render import render_task_frame

    some = tmp_path / "some.file"  # the checks come before any file is read
    some.write_text("{}")
    for call, msg in [
        (lambda: collect_demos("occluded-marker", 0), "episodes must be >= 1, got 0"),
        (lambda: collect_demos("occluded-marker", 1, seed=-1), "seed must be >= 0, got -1"),
        (lambda: collect_demos("occluded-marker", 1, workers=0), "workers must be >= 1 (1 runs everything in this "
                                                                   "process), got 0"),
        (lambda: collect_demos("occluded-marker", 1, perturbations=["reposition"]), "perturbations reposition carries"),
        (lambda: render_task_frame("occluded-marker", 0, tmp_path / "f.png", steps=-1), "steps must be >= 0, got -1"),
        (lambda: offline_action_error(some, some, windows=0), "windows must be >= 1, got 0"),
        (lambda: ProbeConfig(lookahead=0).check(), "lookahead, steps and hidden must be >= 1, got 0, 400, 64"),
        (lambda: DemoDataset(tmp_path / "none.h5"), f"dataset '{tmp_path / 'none.h5'}' does not exist: collect one with "
                                                    "`consensus collect`, or give an existing dataset's path"),
    ]:
        with pytest.raises(ConsensusError) as e:
            call()
        assert str(e.value).startswith(msg), (str(e.value), msg)
    out = tmp_path / "out"
    for args, msg in [
        (("collect", "-n", 0, "-o", out), "--episodes must be >= 1, got 0"),
        (("collect", "-n", 1, "--seed", -1, "-o", out), "--seed must be >= 0, got -1"),
        (("collect", "-n", 1, "-p", "reposition", "-o", out), "--perturb reposition carries"),
        (("render", "--steps", -1, "-o", out), "--steps must be >= 0, got -1"),
        (("offline-eval", some, "--data", some, "--windows", 0), "--windows must be >= 1, got 0"),
        (("modality-probe", some, "--lookahead", 0), "--lookahead, --steps and --hidden must be >= 1, got 0, 400, 64"),
    ]:
        one_line_error(run(*args), msg)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["some.file"]
