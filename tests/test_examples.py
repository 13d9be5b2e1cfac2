"""Every script in examples/ runs, as a user would run it, on tiny inputs (random tiny experts for the
simulator, short episodes): a renamed option or a moved function breaks this test, not a user's afternoon."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from consensus_cli.evaluation.bench import build_default_policies

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("examples")
    build_default_policies(d, size="tiny")  # policy.json (rgb + tactile, 0.5/0.5), rgb.st, tactile.st
    return d


def run(args: list, cwd: Path, env: dict | None = None, timeout: int = 300) -> str:
    full_env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", **(env or {})}
    res = subprocess.run([str(a) for a in args], cwd=cwd, env=full_env, capture_output=True, text=True,
                         timeout=timeout)
    assert res.returncode == 0, f"{args}\n{res.stdout[-2000:]}\n{res.stderr[-3000:]}"
    return res.stdout


def test_every_example_is_covered():
    scripts = {p.name for p in EXAMPLES.iterdir() if p.suffix in (".py", ".sh")}
    covered = {"approach_heading.py", "python_api.py", "read_importance.py", "spoon_hang_ablation.py",
               "synthetic_composition.py", "trace_episode.py", "incremental_composition.sh",
               "puzzle_insertion_misses.py"}
    assert scripts == covered, f"examples without a test: {sorted(scripts - covered)}"


def test_python_api(work):
    out = run([sys.executable, EXAMPLES / "python_api.py", "policy.json", "--max-steps", "12"], work)
    assert "consensus weights" in out and "rollout success rate" in out


def test_approach_heading(work):
    out = run([sys.executable, EXAMPLES / "approach_heading.py", "policy.json", "rgb.st", "--seeds", "1000-1000",
               "--samples", "2"], work)
    assert "mean heading error" in out


def test_trace_episode(work):
    out = run([sys.executable, EXAMPLES / "trace_episode.py", "policy.json", "--seed", "1000", "--steps", "10",
               "--every", "5"], work)
    assert "new chunk" in out and "success" in out


def test_importance_then_read_importance(work):
    run(["consensus", "importance", "policy.json", "-n", "1", "--max-steps", "6", "--stride", "3", "--draws", "1",
         "--out", "imp"], work)
    out = run([sys.executable, EXAMPLES / "read_importance.py", "imp/importance.csv"], work)
    assert "episode 0" in out and "before contact" in out


def test_spoon_hang_ablation(work):
    out = run([sys.executable, EXAMPLES / "spoon_hang_ablation.py", "--seeds", "0-0"], work)
    assert "feeling the hang" in out and "head assumed under the TCP" in out


def test_puzzle_insertion_misses_blind_scripted_expert(work):
    # carried as if centred between the pads, seed 0's goat (7 mm off along them) comes down 7 mm off its hole
    out = run([sys.executable, EXAMPLES / "puzzle_insertion_misses.py", "--scripted", "--blind", "--seeds", "0-0"], work)
    assert "success 0/1" in out and "goat in hand y" in out and ", out |" in out


def test_synthetic_composition(work):
    out = run([sys.executable, EXAMPLES / "synthetic_composition.py", "--steps", "20", "--router-steps", "10",
               "--windows", "8", "--out", "synth"], work)
    assert "composed 0.5/0.5" in out and "regime 1" in out


def test_incremental_composition(tmp_path):
    run(["bash", EXAMPLES / "incremental_composition.sh"], tmp_path,
        env={"EPISODES": "2", "STEPS": "4", "SIZE": "tiny", "EVAL": "1", "TIME_LIMIT": "1"})
    for f in ("demos.h5", "rgb.st", "tac.st", "policy.json", "composed.json", "rgb_only.json"):
        assert (tmp_path / f).is_file(), f
