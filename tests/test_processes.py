"""Worker processes as a user meets them: --workers is capped at the machine and the work (and says so), an
impossible count is one line, workers die with a killed parent, and a killed `consensus run` resumes."""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from conftest import one_line_error

from consensus_cli.cli.app import app
from consensus_cli.procs import cap_workers, machine_cpus

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc for the worker pids")

runner = CliRunner()
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def _children(pid: int) -> set[int]:
    out = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out |= {int(c) for c in (task / "children").read_text().split()}
        except OSError:
            pass
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _workers(pid: int) -> set[int]:
    """The parent's multiprocessing workers (spawn_main), not its resource tracker."""
    return {c for c in _children(pid) if "spawn_main" in _cmdline(c)}


def _kill_and_check_workers_go(proc: subprocess.Popen, want: int, timeout_s: float = 120.0,
                               settle_s: float = 0.5) -> set[int]:
    deadline = time.monotonic() + timeout_s
    workers: set[int] = set()
    while time.monotonic() < deadline and proc.poll() is None:
        workers = _workers(proc.pid)
        if len(workers) >= want:
            break
        time.sleep(0.1)
    assert proc.poll() is None, proc.communicate()
    assert len(workers) == want, (workers, [_cmdline(w) for w in workers])
    time.sleep(settle_s)  # let them get into their work
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    gone_by = time.monotonic() + 5.0
    while time.monotonic() < gone_by and any(_alive(w) for w in workers):
        time.sleep(0.1)
    left = [w for w in workers if _alive(w)]
    for w in left:  # do not leave them to the next test
        os.kill(w, signal.SIGKILL)
    assert not left, f"workers {left} outlived their killed parent"
    return workers


def test_impossible_worker_counts_are_one_line(tmp_path):
    for args in (["collect", "-n", "1", "-j", "0", "-o", tmp_path / "d.h5"],
                 ["rollout", "scripted", "-n", "1", "-j", "-3", "-o", tmp_path / "r.json"],
                 ["importance", tmp_path / "p.json", "-j", "0", "-o", tmp_path / "imp"]):
        one_line_error(runner.invoke(app, [str(a) for a in args]), "--workers must be >= 1")
    assert not list(tmp_path.iterdir())


def test_cap_says_why_on_stderr(capsys):
    cpus = machine_cpus()
    assert cap_workers(1, 10) == 1 and capsys.readouterr().err == ""
    assert cap_workers(1000, 3) == min(3, cpus)
    assert re.fullmatch(rf"--workers 1000 capped to {min(3, cpus)}: .*\n", capsys.readouterr().err)
    assert cap_workers(10 * cpus, 10**6, per_cpu=2, flag="-j") == 2 * cpus
    assert f"-j {10 * cpus} capped to {2 * cpus}: this process may use {cpus} CPU" in capsys.readouterr().err


def test_collect_workers_are_capped_and_die_with_a_killed_parent(tmp_path):
    """`collect --workers 1000` on this machine: capped (said on stderr) to the CPUs and the episodes; SIGKILL
    the command while its pool collects, and every worker is gone within seconds (no orphan keeps simulating)."""
    want = min(machine_cpus(), 3)
    proc = subprocess.Popen([sys.executable, "-m", "consensus_cli", "collect", "-n", "3", "-j", "1000",
                             "-o", str(tmp_path / "d.h5")], env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    if want == 1:  # a one-CPU machine runs it serially: nothing to orphan
        _, err = proc.communicate(timeout=300)
        assert "--workers 1000 capped to 1" in err
        return
    _kill_and_check_workers_go(proc, want)
    err = proc.stderr.read()
    assert f"--workers 1000 capped to {want}: this process may use {machine_cpus()} CPU" in err, err
    assert not (tmp_path / "d.h5").exists()


def test_recipe_trainings_die_with_a_killed_run(tmp_path):
    """`consensus run` trains in worker processes (recipe workers = 2): SIGKILL the run mid-training and the
    trainings stop within seconds instead of training on (here for ever) with nobody to record them."""
    if machine_cpus() < 2:
        pytest.skip("one CPU: the recipe's workers are capped to 1, the trainings run in the runner's process")
    recipe = tmp_path / "two.toml"
    recipe.write_text(RECIPE.replace("workers = 1", "workers = 2").replace("steps = 2", "steps = 1000000")
                      + '\n[[train]]\nname = "state2"\nmodality = "state"\nK = 1\nsize = "tiny"\nsteps = 1000000\n'
                        'batch_size = 4\n')
    proc = subprocess.Popen([sys.executable, "-m", "consensus_cli", "run", str(recipe), "--out", str(tmp_path / "run")],
                            env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        _kill_and_check_workers_go(proc, 2, settle_s=2.0)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert not (tmp_path / "run" / "experts" / "state.st").exists()


def test_lockstep_env_workers_die_with_a_killed_parent(tmp_path):
    code = ("import time\nfrom consensus_cli.evaluation.lockstep import EnvWorkers\n"
            "with EnvWorkers(2, 'occluded-marker'):\n    print('ready', flush=True)\n    time.sleep(600)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    _kill_and_check_workers_go(proc, 2)


def test_without_pdeathsig_a_watcher_thread_ends_the_orphan(tmp_path):
    """Where prctl is not there (macOS, BSD) die_with_parent's thread sees the parent gone and exits."""
    code = ("import multiprocessing as mp, sys, time\n"
            "def child():\n"
            "    sys.platform = 'darwin'  # no prctl: only the watcher thread\n"
            "    from consensus_cli.procs import die_with_parent\n"
            "    die_with_parent()\n"
            "    time.sleep(600)\n"
            "if __name__ == '__main__':\n"
            "    p = mp.get_context('spawn').Process(target=child, daemon=False)\n"
            "    p.start()\n"
            "    time.sleep(600)\n")
    script = tmp_path / "orphan.py"
    script.write_text(code)
    proc = subprocess.Popen([sys.executable, str(script)], env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    _kill_and_check_workers_go(proc, 1, settle_s=1.5)


RECIPE = """
name = "resume"
task = "occluded-marker"
workers = 1

[collect]
episodes = 2
seed = 0

[[train]]
name = "state"
modality = "state"
K = 1
size = "tiny"
steps = 2
batch_size = 4

[[policy]]
name = "s"
kind = "expert"
expert = "state"

[evaluate]
episodes = 1
seed = 1000
env = { time_limit_s = 1.0 }
"""


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_killed_run_resumes_without_redoing_finished_steps(tmp_path):
    recipe = tmp_path / "resume.toml"
    recipe.write_text(RECIPE)
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "consensus_cli", "run", str(recipe), "--out", str(out)]
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    data, ledger = out / "data" / "demos.h5", out / "steps.json"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:  # the first step done and recorded
        if ledger.is_file() and "collect" in json.loads(ledger.read_text()).get("steps", {}):
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    first = (data.stat().st_mtime_ns, _sha(data))
    assert not (out / "report.md").exists()

    res = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    last = json.loads(ledger.read_text())["last_run"]
    assert last["collect"] == "skipped" and last["train:state"] == "ran" and last["report"] == "ran", last
    assert (data.stat().st_mtime_ns, _sha(data)) == first  # the finished step was not redone
    from consensus_cli.policy.composed import load_policy

    result = json.loads((out / "results" / "s.json").read_text())  # whole outputs: they parse and load
    assert result["episodes"] == 1 and "s" in (out / "report.md").read_text()
    assert load_policy(out / "policies" / "s.json").experts
