"""`run` (execute a recipe end to end) and `bench` (env speed, cost of composition)."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Optional

import typer

from consensus_cli.cli.common import (CONTEXT, TASK_NAMES, Size, Task, alias, console, flag, force_option, guarded, next_step, out,
                                      parse_csv)
from consensus_cli.devices import DEVICE_HELP
from consensus_cli.errors import ConsensusError
from consensus_cli.fileio import check_input, check_output


def register(app: typer.Typer) -> None:
    app.command("run", help="Execute a recipe (recipes/*.toml) end to end; up-to-date steps are skipped.",
                context_settings=CONTEXT)(guarded(run_cmd))
    app.command("bench", help="Env steps/s with all sensors, and time per chunk of a composed policy vs a single expert.",
                context_settings=CONTEXT)(guarded(bench_cmd))


def run_cmd(
    recipe: Path = typer.Argument(..., help="Recipe file, e.g. recipes/occluded_marker.toml."),
    out_dir: Path = typer.Option(..., "--out", "-o", help="Run folder (data, experts, policies, results, report.md)."),
    only: Optional[str] = typer.Option(None, "--only", help="Comma-separated steps or kinds to run, e.g. train:rgb,eval."),
    force: bool = typer.Option(False, "--force", help="Re-run the (selected) steps even when up to date."),
    progress: bool = typer.Option(False, "--progress", help="Show training progress bars (serial trainings only)."),
    plan: bool = typer.Option(False, "--plan", help="Say what each step would do and why; run nothing, write nothing."),
):
    from consensus_cli.experiments.pipeline import run_recipe
    from consensus_cli.experiments.recipe import load_recipe, resolve_recipe

    if os.path.lexists(recipe) or len(recipe.parts) > 1:  # a path: what is wrong with it, if anything
        check_input(recipe, "recipe", "recipe (.toml)")
    else:
        resolve_recipe(recipe)  # a bundled recipe by name, or the names there are
    check_output(out_dir, True, "--out", what="run", folder=True)  # a run folder resumes: never refused
    r = load_recipe(recipe)
    if plan:
        _print_plan(r, recipe, out_dir, parse_csv(only), force)
        return
    t0 = time.perf_counter()
    outcomes = run_recipe(r, out_dir, only=parse_csv(only), force=force,
                          log=lambda msg: console.print(msg, highlight=False), show_progress=progress)
    wall = time.perf_counter() - t0
    from rich.table import Table

    table = Table(title=f"{r.name}: {out_dir}")
    table.add_column("step")
    table.add_column("status")
    table.add_column("seconds", justify="right")
    for o in outcomes:
        table.add_row(o.id, o.status, f"{o.seconds:.1f}" if o.status == "ran" else "")
    out.print(table)
    ran = sum(o.status == "ran" for o in outcomes)
    skipped = sum(o.status == "skipped" for o in outcomes)
    out.print(f"{ran} steps ran, {skipped} skipped (up to date), in {wall:.1f} s; "
              f"report: {out_dir / 'report.md'}")
    next_step(f"open {out_dir / 'report.md'}   |   consensus run {recipe} --out {out_dir} --only eval --force")


def _print_plan(r, recipe: Path, out_dir: Path, only: list[str], force: bool) -> None:
    from rich.table import Table

    from consensus_cli.experiments.pipeline import plan_recipe

    planned, _ = plan_recipe(r, out_dir, only=only, force=force)
    table = Table(title=f"plan of {r.name}: {out_dir}")
    for col in ("step", "state", "why"):
        table.add_column(col)
    for ps in planned:
        table.add_row(ps.id, ps.state, ps.reason)
    out.print(table)
    counts = {k: sum(ps.state == k for ps in planned) for k in ("run", "resume", "up to date", "blocked")}
    line = (f"{counts['run']} steps to run, {counts['resume']} to resume, "
            f"{counts['up to date']} up to date")
    if counts["blocked"]:
        line += f", {counts['blocked']} blocked (an input that no selected step writes: drop --only or include that step)"
    out.print(line)
    next_step(f"consensus run {recipe} --out {out_dir}")


def bench_cmd(
    policy_arg: Optional[Path] = typer.Argument(None, metavar="POLICY",
                                                help="Composed policy manifest (.json) \\[default: experts of --size "
                                                     "built here]."),
    task: Task = typer.Option("occluded-marker", "--task", metavar="TASK", help=f"Task whose env is timed: {TASK_NAMES}."),
    policy_old: Optional[Path] = typer.Option(None, "--policy", hidden=True, help="Old spelling of the POLICY argument."),
    single: Optional[Path] = typer.Option(None, "--single", help="Single expert file (.st) to compare against."),
    size: Size = typer.Option("small", "--size", help="Network size of the experts built without POLICY/--single."),
    env_steps: int = typer.Option(200, "--env-steps", help="Env steps to time."),
    repeats: int = typer.Option(5, "--repeats", help="Timed chunks per variant (median reported)."),
    ddpm_repeats: int = typer.Option(1, "--ddpm-repeats", help="Timed DDPM-100 chunks of the composed policy (0: skip)."),
    threads: Optional[int] = typer.Option(None, "--threads", help="Torch threads for the real-time factor (default: one per core)."),
    rollout_episodes: int = typer.Option(0, "--rollout-episodes",
                                         help="Episodes to time serial against lockstep rollouts of the composed policy (0: skip)."),
    rollout_workers: int = typer.Option(2, "--rollout-workers", help="Env workers of the lockstep rollouts (capped "
                                        "at 2 per CPU and the episodes)."),
    train_modalities: str = typer.Option("rgb,tactile", "--train-modalities",
                                         help="Modalities whose training step to time (comma-separated)."),
    train_size: Size = typer.Option("small", "--train-size", help="Network size for the training timing."),
    train_batch_size: int = typer.Option(32, "--train-batch-size", help="Batch size of the timed training steps."),
    train_steps: int = typer.Option(3, "--train-steps", help="Timed training steps per modality (0: skip)."),
    baseline: Optional[Path] = typer.Option(None, "--baseline", help="An earlier `bench --out` JSON to compare against."),
    out_path: Optional[Path] = typer.Option(None, "--out", "-o", help="Write the numbers as JSON."),
    device: str = typer.Option("auto", "--device", help="Where chunks, the rollouts' policy and training steps run "
                                                        "(the env stays on the CPU): " + DEVICE_HELP),
    force: bool = force_option("the --out JSON"),
):
    from rich.table import Table

    from consensus_cli.devices import resolve_device
    from consensus_cli.evaluation.bench import run_bench
    from consensus_cli.fileio import read_json, write_json_atomic

    if policy_arg is not None and policy_old is not None and policy_arg != policy_old:
        raise ConsensusError(f"bench got two policies, {policy_arg} and --policy {policy_old}: give one (the argument)")
    policy = alias(policy_old, policy_arg)
    for what, path in (("policy", policy), ("--single", single), ("--baseline", baseline)):
        if path is not None:
            check_input(path, what, "file")
    if out_path is not None:
        check_output(out_path, force, "--out", what="JSON")
    dev = resolve_device(device)  # a missing GPU is one line before anything is timed
    mods = tuple(m.strip() for m in train_modalities.split(",") if m.strip())
    base = read_json(baseline, "bench result") if baseline is not None else None
    res = run_bench(task, policy=policy, single=single, env_steps=env_steps, repeats=repeats, train_modalities=mods,
                    train_size=train_size, train_batch_size=train_batch_size, train_steps=train_steps, size=size,
                    threads=threads, ddpm_repeats=ddpm_repeats, rollout_episodes=rollout_episodes,
                    rollout_workers=rollout_workers, baseline=base, device=dev, name=flag)
    on = f", {res['device']}" if "device" in res else ""
    t = Table(title=f"bench on {res['task']} ({res['cpu_count']} cores{on}, torch {res['torch_version']})")
    t.add_column("metric")
    t.add_column("value", justify="right")
    env = res["env"]
    t.add_row("env steps/s (both cameras, both pads)", f"{env['steps_per_s']:.1f}  ({env['ms_per_step']:.1f} ms/step)")
    phases = [(k[3:], v) for k, v in env.items() if k.startswith("ms_") and k not in ("ms_per_step", "ms_per_reset")]
    if phases:
        t.add_row("env step by phase (ms)", ", ".join(f"{k} {v:.1f}" for k, v in phases))
    t.add_row("env reset", f"{env['ms_per_reset']:.0f} ms")
    for n, c in res["chunks"].items():
        t.add_row(f"chunk, {n}: {'+'.join(c['experts'])} ({c['subpolicies']} sub-policies, {c['sampler']}, "
                  f"{c['path']}, 1 thread)", f"{c['median_s_per_chunk'] * 1000:.1f} ms (median of {len(c['s_per_chunk'])})")
    r = res["ratios"]
    t.add_row("composed / single expert (stacked)", f"{r['composed_vs_single']:.2f}x")
    t.add_row("reference loop / stacked (composed)", f"{r['reference_vs_stacked']:.2f}x")
    if "ddpm_vs_ddim" in r:
        t.add_row("DDPM-100 / DDIM-16 (composed)", f"{r['ddpm_vs_ddim']:.2f}x")
    rt = res["realtime"]
    t.add_row(f"real-time factor, composed ({rt['threads']} threads; chunk / {rt['robot_s_per_chunk']:.1f} s of robot time)",
              f"{rt['factor']:.3f}  ({rt['median_s_per_chunk'] * 1000:.1f} ms/chunk)")
    if "rollout" in res:
        ro = res["rollout"]
        for mode, what in (("serial", "one process"), ("pool", f"{ro['workers']} processes, chunks at batch 1"),
                           ("lockstep", f"{ro['workers']} env workers, batched chunks")):
            t.add_row(f"rollouts, {mode} ({what}; {ro['episodes']} episodes)", f"{ro[mode]['episodes_per_s']:.3f} episodes/s")
        t.add_row("rollouts, lockstep / serial", f"{ro['ratios']['lockstep/serial']:.2f}x")
    for m, tr in res.get("training", {}).items():
        t.add_row(f"training {m} ({tr['size']}, K={tr['K']}, batch {tr['batch_size']})",
                  f"{tr['samples_per_s']:.0f} samples/s  ({tr['median_s_per_step'] * 1000:.0f} ms/step)")
    for n, v in res.get("vs_baseline", {}).items():
        t.add_row(f"vs baseline: {n}", f"{v:.2f}x")
    t.add_row("peak RSS", f"{res['peak_rss_mb']:.0f} MB")
    out.print(t)
    out.print(f"policies: {res['policies_source']}")
    if res.get("note"):
        out.print(f"note: {res['note']}")
    if out_path is not None:
        write_json_atomic(out_path, res)
        out.print(f"wrote {out_path}")
