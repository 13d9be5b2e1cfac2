"""What every command shares: one-line errors, the console, option parsing helpers."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Callable, Literal

import typer
from rich.console import Console

from consensus_cli.errors import ConsensusError
from consensus_cli.sim.registry import ALIASES, TASKS

DEFAULT_DATA = Path("demos.h5")  # what collect writes and every command that reads demonstrations opens

# The fixed choices of the options, as typer choices: `--help` lists them, shell completion offers them and
# a wrong value is a usage error naming them. Written out here (the modules that own them import torch, the
# CLI starts without it); tests/test_cli_polish.py pins each list to its owner's.
TASK_CHOICES = tuple(name.replace("_", "-") for name in TASKS)
Task = Literal[TASK_CHOICES]  # type: ignore[valid-type]
Size = Literal["tiny", "small", "paper", "paper-baseline"]  # policy.config.NETWORK_SIZES
Precision = Literal["fp32", "bf16", "fp16"]  # devices.PRECISIONS
Sampler = Literal["ddpm", "ddim"]  # diffusion.samplers.SAMPLERS
Views = Literal["modality", "init"]  # policy.config.VIEWS
Fusion = Literal["none", "concat", "moe"]  # policy.config.FUSIONS
Variant = Literal["modality", "subpolicy", "timestep"]  # policy.router.ROUTER_VARIANTS
Split = Literal["valid", "train"]
RouterSplit = Literal["valid", "train_router", "train"]  # train_router: the demos a dataset holds out for routers
JointRouter = Literal["learned", "equal"]
RouterWindows = Literal["router", "all"]  # training.train_composed.ROUTER_WINDOWS
Storage = Literal["fp16", "fp32"]  # policy.pack.STORAGES
TASK_NAMES = ", ".join(TASK_CHOICES)


def normalize_token(token: str) -> str:
    """Task aliases (marker, occluded_marker, consensus/OccludedMarker-v0, ...) onto the listed choice."""
    low = token.strip().lower()
    name = ALIASES.get(low, low.replace("-", "_"))
    return name.replace("_", "-") if name in TASKS else token


# every command: `-h` as `--help`, task aliases accepted by the --task choice
CONTEXT = {"help_option_names": ["-h", "--help"], "token_normalize_func": normalize_token}

console = Console(stderr=True)
out = Console()


def guarded(fn: Callable) -> Callable:
    """Turn a ConsensusError into one line on stderr and exit code 2 (never a traceback)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except ConsensusError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(code=2)

    return wrapper


def force_option(what: str = "the output"):
    return typer.Option(False, "--force", help=f"Replace {what} if it exists (without it an existing output is refused).")


def flag(key: str) -> str:
    """The command-line flag of an option the library names by its key: gate_threshold -> --gate-threshold."""
    return "--" + key.replace("_", "-")


def flags(**renamed: str) -> Callable[[str], str]:
    """``flag``, but with the options whose flag is not their key's spelling: ``flags(K="--subpolicies")``."""
    return lambda key: renamed[key] if key in renamed else flag(key)


def alias(old, new):
    """The value of an option whose old, hidden spelling (e.g. --out-dir for --out) was given, else the new one's."""
    return new if old is None else old


def parse_csv(text: str | None) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()] if text else []


def next_step(msg: str) -> None:
    """The command to run next, on one line however narrow the terminal (so it can be copied as printed)."""
    out.print(f"[dim]next:[/dim] {msg}", soft_wrap=True)
