"""The command tree as a user meets it: help on every option and argument, the choices listed (and a wrong one a
usage error), the same short flags and output option everywhere, the policy as the positional argument, the
old spellings still accepted, shell completion, and a start-up that imports neither torch nor pybullet."""

from __future__ import annotations

import enum
import os
import subprocess
import sys
import typing

import pytest
import typer
from typer.testing import CliRunner

from conftest import one_line_error

from consensus_cli.cli import common
from consensus_cli.cli.app import app

runner = CliRunner()
WIDE = {"COLUMNS": "400", "TERMINAL_WIDTH": "400"}
# option names whose values are a fixed list: each must be a typer choice (Literal or Enum)
CHOICE_NAMES = {"task", "size", "train_size", "precision", "sampler", "views", "fusion", "variant", "split"}
OUT_NAMES = {"out", "out_path", "out_dir"}


def _commands():
    group = typer.main.get_command(app)
    return sorted(group.commands.items())


def _choices(param) -> tuple[str, ...] | None:
    ann = getattr(getattr(param, "type_descriptor", None), "annotation", None)
    args = [a for a in typing.get_args(ann) if a is not type(None)] if typing.get_origin(ann) is typing.Union else [ann]
    ann = args[0] if len(args) == 1 else ann
    if typing.get_origin(ann) is typing.Literal:
        return tuple(str(v) for v in typing.get_args(ann))
    if isinstance(ann, type) and issubclass(ann, enum.Enum):
        return tuple(str(m.value) for m in ann)
    return None


def _help(*args) -> str:
    res = runner.invoke(app, [*args, "--help"], env=WIDE)
    assert res.exit_code == 0, res.output
    return " ".join(res.output.replace("│", " ").split())


def test_every_parameter_has_help_and_every_choice_is_listed():
    missing, free, unlisted = [], [], []
    for name, cmd in _commands():
        assert (cmd.help or "").strip(), f"{name} has no help"
        text = _help(name)
        for p in cmd.params:
            if not (getattr(p, "help", None) or "").strip():
                missing.append(f"{name} {p.name}")
            choices = _choices(p)
            if p.name in CHOICE_NAMES and choices is None:
                free.append(f"{name} --{p.name}")
            for c in choices or ():
                if not p.hidden and c not in text:
                    unlisted.append(f"{name} --{p.name} {c}")
    assert not missing, f"parameters without help: {missing}"
    assert not free, f"choice options taking any string: {free}"
    assert not unlisted, f"choices --help does not list: {unlisted}"


def test_the_cli_choices_are_the_library_lists():
    from consensus_cli.devices import PRECISIONS
    from consensus_cli.diffusion.samplers import SAMPLERS
    from consensus_cli.policy.config import FUSIONS, NETWORK_SIZES, VIEWS
    from consensus_cli.policy.router import ROUTER_VARIANTS
    from consensus_cli.sim import canonical_task
    from consensus_cli.sim.registry import TASKS

    args = typing.get_args
    assert [canonical_task(t) for t in args(common.Task)] == list(TASKS)
    assert args(common.Size) == tuple(NETWORK_SIZES) and args(common.Precision) == PRECISIONS
    assert args(common.Sampler) == SAMPLERS and args(common.Views) == VIEWS and args(common.Fusion) == FUSIONS
    assert args(common.Variant) == ROUTER_VARIANTS
    from consensus_cli.training.train_composed import ROUTER_WINDOWS

    assert args(common.RouterWindows) == ROUTER_WINDOWS
    from consensus_cli.policy.pack import STORAGES

    assert set(args(common.Storage)) == set(STORAGES)


def test_the_same_flags_everywhere():
    odd = []
    positional = {}
    for name, cmd in _commands():
        for p in cmd.params:
            opts = set(p.opts)
            if p.name in OUT_NAMES and p.param_type_name == "option" and not {"-o", "--out"} <= opts:
                odd.append(f"{name}: {sorted(opts)} (want -o/--out)")
            if p.name == "episodes" and not {"-n", "--episodes"} <= opts:
                odd.append(f"{name}: {sorted(opts)} (want -n/--episodes)")
            if p.name == "workers" and not {"-j", "--workers"} <= opts:
                odd.append(f"{name}: {sorted(opts)} (want -j/--workers)")
            if p.param_type_name == "argument":
                positional.setdefault(name, []).append(p.name)
            if p.param_type_name == "option" and p.name.startswith("policy") and not p.hidden:
                odd.append(f"{name}: the policy is an option {sorted(opts)}, not the positional argument")
    assert not odd, odd
    for name in ("rollout", "importance", "offline-eval", "bench"):
        assert any(a.startswith("policy") for a in positional.get(name, [])), (name, positional.get(name))


def test_a_wrong_choice_is_a_usage_error_naming_the_choices(tmp_path):
    res = runner.invoke(app, ["train-expert", "-m", "rgb", "--size", "huge", "-o", str(tmp_path / "x.st")], env=WIDE)
    text = " ".join(res.output.replace("│", " ").split())
    assert res.exit_code == 2 and isinstance(res.exception, SystemExit), res.output
    assert "'huge' is not one of 'tiny', 'small', 'paper', 'paper-baseline'" in text, text
    assert "Traceback" not in res.output and not list(tmp_path.iterdir())


def test_task_aliases_and_old_spellings_still_parse(tmp_path):
    """--task marker / occluded_marker reach the command; train --out-dir and bench --policy (hidden) still
    work: each run stops at its first check, which names what was given."""
    for task in ("marker", "occluded_marker", "Occluded-Marker"):
        one_line_error(runner.invoke(app, ["collect", "--task", task, "-j", "0", "-o", str(tmp_path / "d.h5")]),
                       "--workers must be >= 1")
    one_line_error(runner.invoke(app, ["train", "--modalities", "rgb", "--data", str(tmp_path / "none.h5"),
                                       "--out-dir", str(tmp_path / "run")]), f"--data '{tmp_path / 'none.h5'}' does not exist")
    one_line_error(runner.invoke(app, ["bench", "--policy", str(tmp_path / "p.json")]),
                   f"policy '{tmp_path / 'p.json'}' does not exist")
    one_line_error(runner.invoke(app, ["bench", str(tmp_path / "p.json")]), f"policy '{tmp_path / 'p.json'}' does not exist")
    one_line_error(runner.invoke(app, ["bench", str(tmp_path / "a.json"), "--policy", str(tmp_path / "b.json")]),
                   "give one (the argument)")
    assert not list(tmp_path.iterdir())


def test_shell_completion_is_offered():
    assert "--install-completion" in _help() and "--show-completion" in _help()
    # the bash script through Click's completion variable: `--show-completion` detects the shell from the
    # process tree, which fails where the suite runs as a background job with no shell above it
    env = {**os.environ, "_CONSENSUS_COMPLETE": "source_bash"}
    res = subprocess.run([sys.executable, "-m", "consensus_cli"], capture_output=True, text=True, timeout=60, env=env)
    assert res.returncode == 0 and "complete" in res.stdout and "consensus" in res.stdout, res.stdout + res.stderr


def test_every_help_renders_without_torch_or_pybullet():
    """`consensus --help`, `--version` and each command's --help build and print without the heavy imports."""
    code = ("import sys\nfrom typer.testing import CliRunner\nfrom consensus_cli.cli.app import app\n"
            "import typer\nnames = list(typer.main.get_command(app).commands)\nr = CliRunner()\n"
            "assert r.invoke(app, ['--version']).exit_code == 0\n"
            "for n in [[]] + [[c] for c in names]:\n    assert r.invoke(app, n + ['--help']).exit_code == 0, n\n"
            "print(sorted(m for m in ('torch', 'pybullet', 'h5py') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]", res.stdout


@pytest.mark.parametrize("flag", ["-h", "--help"])
def test_short_help(flag):
    res = runner.invoke(app, ["rollout", flag])
    assert res.exit_code == 0 and "Usage" in res.output
