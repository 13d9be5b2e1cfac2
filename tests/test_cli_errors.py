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
                       "--steps", "0", "--force"), "--steps must be >= 1")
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
                   "--fusion concat or --fusion moe")
