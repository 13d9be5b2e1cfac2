"""A training that goes wrong says so and leaves nothing broken: Ctrl-C saves a resumable state and names the
command that resumes it; a diverging run (NaN data, a learning rate far too large) stops with one line and writes
no expert; impossible numbers are refused before any work; every run leaves TensorBoard logs and a loss curve."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import one_line_error

from consensus_cli.cli.app import app
from consensus_cli.data.synthetic import SyntheticConfig, write_synthetic
from consensus_cli.errors import ConsensusError
from consensus_cli.training.train_expert import train_expert
from consensus_cli.training.trainer import TrainConfig

runner = CliRunner()
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    p = tmp_path_factory.mktemp("guards") / "demos.h5"
    write_synthetic(p, SyntheticConfig(sources={"features_a": "a"}, n_demos=6, length=20), seed=0)
    return p


def run(*args):
    res = runner.invoke(app, [str(a) for a in args])
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    return res


@pytest.mark.skipif(sys.platform.startswith("win"), reason="POSIX signals")
def test_ctrl_c_saves_the_state_names_the_resume_command_and_exits_130(data, tmp_path):
    out = tmp_path / "feat.st"
    args = ["train-expert", "-m", "features", "--data", str(data), "-o", str(out), "--size", "tiny", "-K", "1",
            "--steps", "100000", "--batch-size", "4", "--quiet"]
    # Ctrl-C as at a terminal even when the suite itself runs as a background job, whose children inherit an
    # ignored SIGINT (and the trainer, by design, then ignores it too)
    proc = subprocess.Popen([sys.executable, "-m", "consensus_cli", *args], env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120
        tb = Path(str(out) + ".tb")
        while not any(tb.glob("events.out.tfevents.*")):  # the writer opens as the loop starts
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.1)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, (stdout, stderr)
    assert "Traceback" not in stderr, stderr
    line = " ".join(stderr.split())
    assert "interrupted at step" in line and f"saved the training state to '{out}.state'" in line, stderr
    assert "resume with: consensus train-expert" in line and line.rstrip().endswith("--resume"), stderr
    assert Path(str(out) + ".state").is_file() and not out.exists(), "the state is kept, no expert written"
    step = int(line.split("interrupted at step ")[1].split()[0])
    assert 0 < step < 100000

    # the named command resumes from that step (a shorter run: it finishes at once)
    res = run(*args[:args.index("--steps") + 1], str(step + 5), *args[args.index("--steps") + 2:], "--resume")
    if res.exit_code == 0:
        assert out.is_file()
    else:  # a changed --steps may be refused as a different run: then it says so in one line
        one_line_error(res, "error:")


def test_nan_in_the_data_stops_the_training_with_one_line_and_writes_no_expert(tmp_path):
    p = tmp_path / "nan.h5"
    write_synthetic(p, SyntheticConfig(sources={"features_a": "a"}, n_demos=6, length=20), seed=0)
    with h5py.File(p, "r+") as f:
        group = next(iter(f["data"].values()))
        a = group["actions"][...]
        a[:] = np.nan
        group["actions"][...] = a
    out = tmp_path / "feat.st"
    res = run("train-expert", "-m", "features", "--data", p, "-o", out, "--size", "tiny", "-K", "1", "--steps", "5",
              "--batch-size", "4", "--quiet")
    assert res.exit_code != 0 and not out.exists()
    lines = [x for x in res.output.strip().splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "nan" in lines[0].lower(), res.output


def test_a_loss_that_turns_nan_stops_the_training_with_one_line_and_keeps_the_old_expert(data, tmp_path,
                                                                                        monkeypatch):
    """An Adam step is bounded by the learning rate, so a tiny network does not blow up on demand (even lr=1, the
    most --lr allows, trains): the divergence is made by a loss that turns NaN from its 8th call (validation calls count), through the real
    train_expert and Trainer."""
    import consensus_cli.training.train_expert as te

    out = tmp_path / "feat.st"
    train_expert(data, "features", out, size="tiny", num_subpolicies=1,
                 train_cfg=TrainConfig(steps=2, batch_size=4, lr=1e-3, seed=0), show_progress=False)
    before = out.read_bytes()
    real, calls = te.expert_loss, []

    def turning_nan(*args, **kwargs):
        loss, logs = real(*args, **kwargs)
        calls.append(1)
        return (loss * float("nan") if len(calls) >= 8 else loss), logs

    monkeypatch.setattr(te, "expert_loss", turning_nan)
    with pytest.raises(ConsensusError, match=r"training diverged at step \d+ of 40 \(loss nan\): lower the learning rate"):
        train_expert(data, "features", out, size="tiny", num_subpolicies=1,
                     train_cfg=TrainConfig(steps=40, batch_size=4, lr=1e-3, seed=0), show_progress=False)
    assert out.read_bytes() == before, "a diverged run leaves the existing expert as it was"


@pytest.mark.parametrize("flag, value, msg", [("--lr", "nan", "--lr"), ("--lr", "-1", "--lr"),
                                              ("--batch-size", "0", "--batch-size"),
                                              ("--seed", "-3", "--seed")])
def test_impossible_numbers_are_refused_in_one_line_before_any_work(data, tmp_path, flag, value, msg):
    out = tmp_path / "feat.st"
    res = run("train-expert", "-m", "features", "--data", data, "-o", out, "--size", "tiny", "--steps", "2",
              flag, value, "--quiet")
    one_line_error(res, msg)
    assert not out.exists() and not Path(str(out) + ".tb").exists()


def test_every_training_leaves_tensorboard_logs_and_a_loss_curve(data, tmp_path):
    out = tmp_path / "feat.st"
    res = run("train-expert", "-m", "features", "--data", data, "-o", out, "--size", "tiny", "-K", "1", "--steps",
              "6", "--batch-size", "4", "--quiet")
    assert res.exit_code == 0, res.output
    events = list(Path(str(out) + ".tb").glob("events.out.tfevents.*"))
    assert len(events) == 1 and events[0].stat().st_size > 0
    png = Path(str(out) + ".loss.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(events[0].parent))
    acc.Reload()
    assert [e.step for e in acc.Scalars("loss/train")] == list(range(1, 7))
    assert acc.Scalars("loss/val"), "validation losses are logged"
