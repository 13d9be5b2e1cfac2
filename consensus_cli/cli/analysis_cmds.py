"""`importance`: perturbation importance of each modality along rollouts; `offline-eval`: action error
against the demonstrations; `phase-loss`: the experts' losses and the router's weights by phase; `compare`:
rollout results over training seeds, and two methods' difference."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from consensus_cli.cli.common import (CONTEXT, DEFAULT_DATA, TASK_NAMES, RouterSplit, Sampler, Split, Task, flag, flags,
                                      force_option, guarded, next_step, out)
from consensus_cli.devices import DEVICE_HELP
from consensus_cli.errors import ConsensusError
from consensus_cli.fileio import check_input, check_output


def register(app: typer.Typer) -> None:
    app.command("importance", help="Perturbation importance of each modality along rollouts (CSV + plot).",
                context_settings=CONTEXT)(guarded(importance_cmd))
    app.command("modality-probe", help="Design check on demos: which modality predicts the next gripper command, where.",
                context_settings=CONTEXT)(guarded(modality_probe_cmd))
    app.command("offline-eval", help="Action error of a policy's sampled chunks against held-out demonstrations (no simulator).",
                context_settings=CONTEXT)(guarded(offline_eval_cmd))
    app.command("phase-loss", help="Each expert's noise-prediction loss, the composed loss and the router's weights, "
                "before and after first touch, on held-out demonstrations: what a loss-fitted router sees.",
                context_settings=CONTEXT)(guarded(phase_loss_cmd))
    app.command("compare", help="Success over training seeds, and the paired difference of two methods, with bootstrap intervals.",
                context_settings=CONTEXT)(guarded(compare_cmd))


def importance_cmd(
    policy: Path = typer.Argument(Path("policy.json"), help="Manifest (.json) or expert file (.st)."),
    task: Optional[Task] = typer.Option(None, metavar="TASK", help=f"{TASK_NAMES} \\[default: the experts' training task]."),
    noise_sigma: float = typer.Option(0.1, "--noise-sigma", help="Std of the Gaussian added to a modality's normalized input."),
    episodes: int = typer.Option(3, "--episodes", "-n", help="Rollout episodes."),
    seed: int = typer.Option(5000, help="First episode seed (must not overlap the training seeds)."),
    draws: int = typer.Option(2, help="Noise draws per step and modality."),
    ema_alpha: float = typer.Option(0.1, "--ema-alpha", help="EMA smoothing of the importance over time."),
    stride: int = typer.Option(1, help="Evaluate every N control steps."),
    max_steps: int = typer.Option(0, "--max-steps", help="Stop each episode after N control steps (0: whole episodes)."),
    out_dir: Path = typer.Option(Path("imp"), "--out", "-o", help="Folder for importance.csv, .png and .json."),
    workers: int = typer.Option(1, "--workers", "-j", help="Envs stepped in lockstep in worker processes, chunks "
                                                           "batched across them (same rows as 1; capped at 2 per CPU "
                                                           "and the episodes)."),
    device: str = typer.Option("auto", "--device", help="Where the policy runs (the envs stay on the CPU): " + DEVICE_HELP
                               + " Under torchrun each process takes its own GPU."),
    shard: Optional[str] = typer.Option(None, "--shard", help="I/N: shard I (0-based) of N, a contiguous block of the "
                                                              "episodes; auto: from RANK/WORLD_SIZE or the SLURM array; "
                                                              "{shard} in --out becomes IofN; join with `consensus merge`."),
    force: bool = force_option("the importance files in --out"),
    health_check: bool = typer.Option(False, "--health-check",
                                      help="Drop an expert whose sensor stream goes NaN, frozen or black, from the "
                                           "chunks and the rows (docs/extensions.md); the summary lists the faults."),
    health_frozen_steps: Optional[int] = typer.Option(None, "--health-frozen-steps",
                                                      help="With --health-check: identical readings in a row that "
                                                           "make a stream frozen \\[default: 10]."),
):
    from rich.progress import Progress

    from consensus_cli.cli.common import console
    from consensus_cli.evaluation.importance import ImportanceConfig, run_importance
    from consensus_cli.evaluation.shards import eval_device, parse_shard, shard_out

    device = str(eval_device(device))  # a missing GPU is one line before any file is read
    cfg = ImportanceConfig(noise_sigma=noise_sigma, episodes=episodes, seed=seed, draws=draws, ema_alpha=ema_alpha,
                           stride=stride, max_steps=max_steps)
    cfg.check(name=flag)
    from consensus_cli.policy.health import health_from_options

    health = health_from_options(health_check, health_frozen_steps,
                                 name=flags(frozen_steps="--health-frozen-steps"))
    from consensus_cli.procs import cap_workers

    cap_workers(workers, episodes, quiet=True)  # 0 or less: one line now; the runner caps (and says so)
    the_shard = parse_shard(shard, name=flag)
    out_dir = shard_out(out_dir, the_shard, auto=str(shard).strip().lower() == "auto",
                        name=flags(path="--out"))
    check_input(policy, "policy", "manifest (.json) or expert file (.st)")
    check_output(out_dir, force, "--out", what="importance folder", folder=True,
                 exists_ok=not (out_dir / "importance.json").exists())
    lo, hi = (0, episodes) if the_shard is None else the_shard.block(episodes)
    with Progress(console=console, transient=True) as prog:
        bar = prog.add_task("importance (chunks)", total=None)  # one advance per importance chunk call

        def chunk(advance: int = 0, total: int | None = None) -> None:
            prog.update(bar, advance=advance, total=total)

        summary = run_importance(policy, task=task, cfg=cfg, out_dir=out_dir, workers=workers, device=device,
                                 shard=the_shard, health=health, chunk_progress=chunk, name=flag)
    fmt = lambda d: ", ".join(f"{k} {v:.4f}" if v is not None else f"{k} -" for k, v in d.items())
    out.print(f"wrote {out_dir}/importance.csv, importance.png, importance.json"
              + ("" if the_shard is None else f" (shard {the_shard}: episodes {lo}..{hi - 1} of {episodes})"))
    out.print(f"mean importance before first contact: {fmt(summary['pre_contact'])}")
    out.print(f"mean importance after first contact:  {fmt(summary['post_contact'])}")
    if "sensor_faults" in summary:
        sf = summary["sensor_faults"]
        out.print(f"sensor faults: {sf['episodes_with_faults']}/{sf['episodes_checked']} episodes"
                  + "".join(f", {k} x{v}" for k, v in sf["faults"].items()))
    if the_shard is not None:
        next_step(f"consensus merge <the {the_shard.count} shards' folders> --out <merged folder>")
        return
    next_step(f"open {out_dir}/importance.png")


def offline_eval_cmd(
    policy: Path = typer.Argument(Path("policy.json"), help="Manifest (.json) or expert file (.st)."),
    data: Path = typer.Option(DEFAULT_DATA, help="Dataset with the demonstrations to compare against."),
    split: Split = typer.Option("valid", help="Which split's demonstrations to compare against."),
    windows: int = typer.Option(64, help="Observation windows to sample (seeded)."),
    seed: int = typer.Option(0, help="Seed of the window draw and the sampler noise."),
    sampler: Optional[Sampler] = typer.Option(None, help="Override the policy's sampler."),
    sampler_steps: int = typer.Option(8, "--sampler-steps", help="With --sampler ddim."),
    eta: float = typer.Option(0.0, "--eta", help="With --sampler ddim: 0 deterministic, 1 ancestral."),
    out_path: Optional[Path] = typer.Option(None, "--out", "-o", help="Write the numbers as JSON."),
    device: str = typer.Option("auto", "--device", help="Where the policy samples its chunks: " + DEVICE_HELP),
    force: bool = force_option("the --out JSON"),
):
    from consensus_cli.cli.compose_cmds import _sampler
    from consensus_cli.evaluation.offline import offline_action_error
    from consensus_cli.evaluation.shards import eval_device
    from consensus_cli.fileio import write_json_atomic

    dev = eval_device(device)  # a missing GPU is one line before any file is read
    check_input(policy, "policy", "manifest (.json) or expert file (.st)")
    check_input(data, "--data", "dataset (.h5)")
    if out_path is not None:
        check_output(out_path, force, "--out", what="JSON")
    smp = _sampler(sampler, sampler_steps, eta) if sampler is not None else None
    r = offline_action_error(policy, data, split=split, windows=windows, seed=seed, sampler=smp, device=dev, name=flag)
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


def phase_loss_cmd(
    policy: Path = typer.Argument(Path("policy.json"), help="Manifest (.json) composing two or more experts."),
    data: Path = typer.Option(DEFAULT_DATA, help="Dataset whose windows to score."),
    split: RouterSplit = typer.Option("valid", help="Split to score: train_router holds the demos a learned router fits on."),
    draws: int = typer.Option(4, help="Noise draws per window (seeded)."),
    seed: int = typer.Option(0, help="Seed of the noise draws."),
    out_path: Optional[Path] = typer.Option(None, "--out", "-o", help="Write the numbers as JSON."),
    force: bool = force_option("the --out JSON"),
):
    from rich.table import Table

    from consensus_cli.evaluation.phase_loss import PHASES, phase_losses
    from consensus_cli.fileio import write_json_atomic

    check_input(policy, "policy", "manifest (.json)")
    check_input(data, "--data", "dataset (.h5)")
    if out_path is not None:
        check_output(out_path, force, "--out", what="JSON")
    r = phase_losses(policy, data, split=split, draws=draws, seed=seed)
    names = list(r[PHASES[0]].get("loss") or r[PHASES[1]].get("loss") or {})
    table = Table(title=f"{policy}: {r['windows']} {split} windows of {data}, {draws} noise draws each")
    for col in ["", *PHASES]:
        table.add_column(col.replace("_", " "), justify="left" if not col else "right")
    fmt = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
    rows = ([("windows", lambda e: str(e["windows"]))]
            + [(f"loss of {m}", lambda e, m=m: fmt(e.get("loss", {}).get(m))) for m in names]
            + [(f"  {part} part, {m}", lambda e, m=m, part=part: fmt(e.get("loss_by_action_part", {}).get(part, {}).get(m)))
               for part in ("ee_pos", "ee_rot6d", "gripper") for m in names]
            + [("composed loss, the policy's weights", lambda e: fmt(e.get("loss_composed"))),
               ("composed loss, equal weights", lambda e: fmt(e.get("loss_equal")))]
            + [(f"weight on {m}", lambda e, m=m: fmt(e.get("weights", {}).get(m))) for m in names]
            + [(f"{m} has the lower own loss (share)", lambda e, m=m: fmt(e.get("lowest_own_loss_share", {}).get(m)))
               for m in names]
            + ([(f"loss-optimal weight on {names[0]}", lambda e: fmt((e.get("loss_optimal_weight") or {}).get(names[0])))]
               if len(names) == 2 else []))
    for label, cell in rows:
        table.add_row(label, *(cell(r[p]) for p in PHASES))
    out.print(table)
    out.print(f"phases: before / from each episode's first touch ({r['episodes_touched']} of {r['episodes']} "
              "episodes touch); the composition as fitted, without gate or prior")
    if out_path is not None:
        write_json_atomic(out_path, r)
        out.print(f"wrote {out_path}")
    next_step(f"consensus importance {policy}")


def modality_probe_cmd(
    data: Path = typer.Argument(DEFAULT_DATA, help="Dataset with train and valid splits."),
    lookahead: int = typer.Option(8, help="Predict the gripper command this many steps ahead."),
    steps: int = typer.Option(400, help="Full-batch Adam steps per classifier."),
    hidden: int = typer.Option(64, help="Hidden units of each classifier."),
    seed: int = typer.Option(0, help="Seed of the classifiers' initialization."),
    out_path: Optional[Path] = typer.Option(None, "--out", "-o", help="Write the numbers as JSON."),
    force: bool = force_option("the --out JSON"),
):
    from rich.table import Table

    from consensus_cli.evaluation.modality_probe import ProbeConfig, modality_probe
    from consensus_cli.fileio import write_json_atomic

    check_input(data, "data", "dataset (.h5)")
    if out_path is not None:
        check_output(out_path, force, "--out", what="JSON")

    cfg = ProbeConfig(lookahead=lookahead, steps=steps, hidden=hidden, seed=seed).check(name=flag)
    r = modality_probe(data, cfg)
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


def compare_cmd(
    files: list[str] = typer.Argument(..., help="Rollout results (`consensus rollout --out`), one per training seed: "
                                                "A1.json A2.json ... [vs B1.json B2.json ...]; one training's "
                                                "files of other seed ranges join with '+': A1.json+A1more.json."),
    out_path: Optional[Path] = typer.Option(None, "--out", "-o", help="Write the numbers as JSON."),
    force: bool = force_option("the --out JSON"),
):
    """Method A over its training seeds; with `vs`, the difference A - B paired on the evaluation seeds (the i-th
    file of each side together, every A file against one B file, or, for sides of other sizes, every A file
    against every B file). 95% intervals: a bootstrap over the training seeds and the evaluation seeds."""
    from rich.table import Table

    from consensus_cli.evaluation.compare import compare_results, joined_files
    from consensus_cli.fileio import write_json_atomic

    if files.count("vs") > 1 or files[0] == "vs" or files[-1] == "vs":
        raise ConsensusError("write the files as A1.json ... vs B1.json ...: one 'vs', with files on both sides")
    cut = files.index("vs") if "vs" in files else len(files)
    a, b = files[:cut], files[cut + 1:]
    for f in a + b:
        for part in joined_files(f):
            check_input(part, "rollout result", "rollout JSON (`consensus rollout --out`)")
    if out_path is not None:
        check_output(out_path, force, "--out", what="JSON")
    r = compare_results(a, b)
    table = Table(title="success over training seeds (95% interval: bootstrap over training and evaluation seeds)")
    for col in ("method", "per training seed", "mean", "95% interval"):
        table.add_column(col, justify="left" if col == "method" else "right")
    for side in ("a", "b"):
        if side in r:
            m = r[side]
            name = m["files"][0] if len(m["files"]) == 1 else f"{m['files'][0]} (+{len(m['files']) - 1})"
            table.add_row(f"{side.upper()}: {name}", ", ".join(f"{k}/{n}" for k, n in zip(m["successes"], m["episodes"])),
                          f"{m['mean']:.2f}", f"[{m['ci95'][0]:.2f}, {m['ci95'][1]:.2f}]")
    out.print(table)
    if "difference" in r:
        d = r["difference"]
        lo, hi = d["ci95"]
        out.print(f"A - B: {d['mean']:+.3f} [{lo:+.3f}, {hi:+.3f}] over {len(d['per_seed'])} pair(s) of runs, {d['design']} "
                  f"({', '.join(f'{x:+.2f}' for x in d['per_seed'])}) on {sum(d['shared_episodes'])} shared episodes; "
                  f"A alone succeeded in {d['only_a']}, B alone in {d['only_b']}")
        out.print("the interval spans 0: these runs cannot tell A from B" if lo <= 0 <= hi else
                  f"the interval excludes 0: {'A' if lo > 0 else 'B'} is ahead on these runs")
    if out_path is not None:
        write_json_atomic(out_path, r)
        out.print(f"wrote {out_path}")
