"""`importance`: perturbation importance of each modality along rollouts; `offline-eval`: action error
against the demonstrations."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from consensus_cli.cli.common import DEFAULT_DATA, guarded, next_step, out


def register(app: typer.Typer) -> None:
    app.command("importance", help="Perturbation importance of each modality along rollouts (CSV + plot).")(guarded(importance_cmd))
    app.command("modality-probe", help="Design check on demos: which modality predicts the next gripper command, where.")(guarded(modality_probe_cmd))
    app.command("offline-eval", help="Action error of a policy's sampled chunks against held-out demonstrations (no simulator).")(guarded(offline_eval_cmd))


def importance_cmd(
    policy: Path = typer.Argument(Path("policy.json"), help="Manifest (.json) or expert file (.st)."),
    task: Optional[str] = typer.Option(None, help="Task \\[default: the experts' training task]."),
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


def offline_eval_cmd(
    policy: Path = typer.Argument(Path("policy.json"), help="Manifest (.json) or expert file (.st)."),
    data: Path = typer.Option(DEFAULT_DATA, help="Dataset with the demonstrations to compare against."),
    split: str = typer.Option("valid", help="valid or train."),
    windows: int = typer.Option(64, help="Observation windows to sample (seeded)."),
    seed: int = typer.Option(0),
    sampler: Optional[str] = typer.Option(None, help="Override the policy's sampler: ddpm or ddim."),
    sampler_steps: int = typer.Option(8, "--sampler-steps", help="With --sampler ddim."),
    eta: float = typer.Option(0.0, "--eta", help="With --sampler ddim: 0 deterministic, 1 ancestral."),
    out_path: Optional[Path] = typer.Option(None, "--out", help="Write the numbers as JSON."),
):
    from consensus_cli.cli.compose_cmds import _sampler
    from consensus_cli.evaluation.offline import offline_action_error
    from consensus_cli.fileio import write_json_atomic

    smp = _sampler(sampler, sampler_steps, eta) if sampler is not None else None
    r = offline_action_error(policy, data, split=split, windows=windows, seed=seed, sampler=smp)
    pe = r["position_error_m"]
    s = r["sampler"]
    out.print(f"{policy} on {r['windows']} {split} windows of {data} ({s['kind']} {s['steps']}"
              + (f", eta {s['eta']:g}" if s["kind"] == "ddim" else "") + f", {r['n_action_steps']} executed actions):")
    out.print(f"  position error mean {pe['mean'] * 100:.2f} cm, median {pe['median'] * 100:.2f} cm, p90 {pe['p90'] * 100:.2f} cm"
              f"  (holding still: {r['hold_baseline_m'] * 100:.2f} cm)")
    out.print(f"  gripper command error {r['gripper_error']:.3f}")
    fc = r["first_chunk"]
    if r["orientation_error_deg"] is not None and fc["orientation_error_deg"] is not None:
        hold = fc["hold_start_orientation_deg"]
        out.print(f"  orientation error mean {r['orientation_error_deg']:.1f} deg; first chunk of each of the "
                  f"{fc['episodes']} episodes {fc['orientation_error_deg']:.1f} deg"
                  + (f" (holding the start orientation: {hold:.1f} deg)" if hold is not None else ""))
    for kind, d in r.get("grasp_decisions", {}).items():
        if d["windows"]:
            out.print(f"  grasps {kind} ({d['runs']} runs, {d['windows']} windows): commands open "
                      f"{d['predicted_open']:.2f} of the executed actions (demonstrations {d['demonstrated_open']:.2f})")
    if out_path is not None:
        write_json_atomic(out_path, r)
        out.print(f"wrote {out_path}")
    next_step(f"consensus rollout {policy}")


def modality_probe_cmd(
    data: Path = typer.Argument(DEFAULT_DATA, help="Dataset with train and valid splits."),
    lookahead: int = typer.Option(8, help="Predict the gripper command this many steps ahead."),
    steps: int = typer.Option(400, help="Full-batch Adam steps per classifier."),
    hidden: int = typer.Option(64, help="Hidden units of each classifier."),
    seed: int = typer.Option(0),
    out_path: Optional[Path] = typer.Option(None, "--out", help="Write the numbers as JSON."),
):
    from rich.table import Table

    from consensus_cli.evaluation.modality_probe import ProbeConfig, modality_probe
    from consensus_cli.fileio import write_json_atomic

    r = modality_probe(data, ProbeConfig(lookahead=lookahead, steps=steps, hidden=hidden, seed=seed))
    fmt = lambda v: "-" if v is None else f"{v:.2f}"
    table = Table(title=f"next gripper command (+{lookahead} steps), balanced accuracy on {r['valid_frames']} valid frames")
    for col in ("inputs", f"grasp decisions ({r['decision_windows']})", "other", "all"):
        table.add_column(col, justify="left" if col == "inputs" else "right")
    for name, row in r["probes"].items():
        table.add_row(name, fmt(row["grasp_decisions"]), fmt(row["other"]), fmt(row["all"]))
    out.print(table)
    out.print("chance is 0.50; a modality the task needs should stand out at grasp decisions")
    if out_path is not None:
        write_json_atomic(out_path, r)
        out.print(f"wrote {out_path}")
    next_step(f"consensus train-expert --data {data} --modality tactile")
