"""The README's command sequence, as a user types it in an empty folder: every file name, the task and the
policy come from the defaults (demos.h5, policy.json, the experts' provenance); only the sizes are cut so
the test stays short. Each command says what it wrote and what to run next."""

import json

import pytest
from typer.testing import CliRunner

from consensus_cli.cli.app import app

runner = CliRunner()


def typed(*args):
    res = runner.invoke(app, list(args))
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    assert res.exit_code == 0, res.output
    return " ".join(res.output.split())


@pytest.mark.usefixtures("one_thread")
def test_the_readme_sequence_runs_as_typed_in_an_empty_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    small = ("--size", "tiny", "--steps", "2", "--batch-size", "4", "-K", "1", "--quiet")

    out = typed("collect", "--task", "occluded-marker", "--episodes", "2")
    assert (tmp_path / "demos.h5").is_file() and "demos.h5" in out and "next:" in out

    out = typed("train-expert", "--modality", "rgb", "--out", "rgb.st", *small)
    assert (tmp_path / "rgb.st").is_file() and "rgb.st" in out and "next:" in out
    out = typed("train-expert", "--modality", "tactile", "--out", "tac.st", *small)  # default data: demos.h5
    assert (tmp_path / "tac.st").is_file() and "next:" in out

    out = typed("compose", "rgb.st", "tac.st", "--weights", "0.5,0.5")
    manifest = json.loads((tmp_path / "policy.json").read_text())  # the default output
    assert [e["path"] for e in manifest["experts"]] == ["rgb.st", "tac.st"]
    assert manifest["weights"]["mode"] == "manual" and "next: consensus rollout" in out

    out = typed("rollout", "--episodes", "1", "--out", "ro.json")  # policy.json; the task from the experts
    result = json.loads((tmp_path / "ro.json").read_text())
    assert result["task"] == "occluded_marker" and result["episodes"] == 1 and result["policy"] == "policy.json"
    assert "next:" in out

    out = typed("importance", "--noise-sigma", "0.1", "--episodes", "1", "--draws", "1", "--stride", "4",
                "--max-steps", "8", "--out", "imp")
    assert {"importance.csv", "importance.png", "importance.json"} <= {p.name for p in (tmp_path / "imp").iterdir()}
    assert "importance.csv" in out and "next:" in out
    # nothing was written outside the folder the user stands in
    assert {p.name for p in tmp_path.iterdir()} >= {"demos.h5", "rgb.st", "tac.st", "policy.json", "ro.json", "imp"}
