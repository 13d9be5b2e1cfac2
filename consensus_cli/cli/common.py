"""What every command shares: one-line errors, the console, option parsing helpers."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Callable

import typer
from rich.console import Console

from consensus_cli.errors import ConsensusError

DEFAULT_DATA = Path("demos.h5")  # what collect writes and every command that reads demonstrations opens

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


def parse_csv(text: str | None) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()] if text else []


def next_step(msg: str) -> None:
    """The command to run next, on one line however narrow the terminal (so it can be copied as printed)."""
    out.print(f"[dim]next:[/dim] {msg}", soft_wrap=True)
