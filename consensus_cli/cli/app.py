"""`consensus`: the Typer application. Each command group lives in its own module and registers itself."""

from __future__ import annotations

import importlib
from typing import Optional

import typer

from consensus_cli import __version__

app = typer.Typer(
    name="consensus",
    help="Multi-modal robot policies from modality-specific diffusion experts composed by consensus weights.",
    no_args_is_help=True,
    add_completion=True,  # --install-completion / --show-completion (bash, zsh, fish, PowerShell)
    context_settings={"help_option_names": ["-h", "--help"]},
    pretty_exceptions_enable=False,
)

COMMAND_MODULES = ["train_cmds", "compose_cmds", "sim_cmds", "analysis_cmds", "experiment_cmds", "interop_cmds"]


def _version(value: bool):
    if value:
        typer.echo(f"consensus {__version__}")
        raise typer.Exit()


@app.callback()
def root(version: Optional[bool] = typer.Option(None, "--version", callback=_version, is_eager=True,
                                                help="Print the version and exit.")):
    """Multi-modal robot policies from modality-specific diffusion experts composed by consensus weights."""


for _name in COMMAND_MODULES:
    try:
        _mod = importlib.import_module(f"consensus_cli.cli.{_name}")
    except ModuleNotFoundError as _e:  # a command group not built yet
        if _e.name != f"consensus_cli.cli.{_name}":
            raise
        continue
    _mod.register(app)


def main() -> None:
    app()
