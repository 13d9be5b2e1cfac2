"""`importance`: perturbation importance of each modality along rollouts."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from consensus_cli.cli.common import guarded, next_step, out


def register(app: typer.Typer) -> None:
    app.command("importance", help="Perturbation importance of each modality along rollouts (CSV + plot).")(guarded(importance_cmd))


def importance_cmd(
    policy: Path = typer.Argument(Path("policy.json"), help="Manifest (.json) or expert file (.st)."),
    task: Optional[str] = typer.Option(None, help="Task [default: the experts' training task]."),
    noise_sigma: float = typer.Option(0.1, "--noise-sigma", help="Std of the Gaussian added to a modality's normalized input."),
    episodes: int = typer.Option(3, help="Rollout episodes."),
    seed: int = typer.Option(5000, help="First episode seed (must not overlap the training seeds)."),
    draws: int = typer.Option(2, help="Noise draws per step and modality."),
    ema_alpha: float = typer.Option(0.1, "--ema-alpha", help="EMA smoothing of the importance over time."),
    stride: int = typer.Option(1, help="Evaluate every N control steps."),
    max_steps: int = typer.Option(0, "--max-steps", help="Stop each episode after N control steps (0: whole episodes)."),
    out_dir: Path = typer.Option(Path("imp"), "--out", help="Folder for importance.csv, .png and .json."),
):
    from rich.progress import Progress

    from consensus_cli.cli.common import console
    from consensus_cli.evaluation.importance import ImportanceConfig, run_importance

    cfg = ImportanceConfig(noise_sigma=noise_sigma, episodes=episodes, seed=seed, draws=draws, ema_alpha=ema_alpha,
                           stride=stride, max_steps=max_steps)
    with Progress(console=console, transient=True) as prog:
        bar = prog.add_task("importance", total=episodes)
        summary = run_importance(policy, task=task, cfg=cfg, out_dir=out_dir,
                                 progress=lambda ep, ok: prog.update(bar, advance=1))
    fmt = lambda d: ", ".join(f"{k} {v:.4f}" if v is not None else f"{k} -" for k, v in d.items())
    out.print(f"wrote {out_dir}/importance.csv, importance.png, importance.json")
    out.print(f"mean importance before first contact: {fmt(summary['pre_contact'])}")
    out.print(f"mean importance after first contact:  {fmt(summary['post_contact'])}")
    next_step(f"open {out_dir}/importance.png")
