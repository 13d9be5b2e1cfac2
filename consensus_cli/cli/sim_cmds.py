"""Simulation commands: ``collect``, ``render``, ``rollout``. The main app calls :func:`register`."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import List, Optional

import typer

from consensus_cli.cli.common import CONTEXT, DEFAULT_DATA, TASK_NAMES, Task, flag, flags, force_option, guarded, next_step
from consensus_cli.devices import DEVICE_HELP
from consensus_cli.errors import ConsensusError
from consensus_cli.fileio import check_input, check_output

DEFAULT_COLLECT_EPISODES = 10  # small, for a quick first dataset; the paper used 80 (marker), 60 (spoon), 50 (puzzle)


def collect(
    task: Task = typer.Option("occluded-marker", "--task", metavar="TASK",
                            help=f"Task to demonstrate: {TASK_NAMES} (or an alias such as marker)."),
    episodes: int = typer.Option(DEFAULT_COLLECT_EPISODES, "--episodes", "-n",
                                 help=f"successful demonstrations to keep (default {DEFAULT_COLLECT_EPISODES}; the paper used 80 for the marker, 60 for the spoon, 50 for the puzzle)"),
    out: Path = typer.Option(DEFAULT_DATA, "--out", "-o", help="dataset to write (HDF5, robomimic layout)"),
    seed: int = typer.Option(0, "--seed", help="first seed; seeds seed, seed+1, ... are tried in order"),
    workers: int = typer.Option(1, "--workers", "-j", help="parallel processes (same result as serial; capped at the "
                                "CPUs and the episodes)"),
    valid_fraction: float = typer.Option(0.1, "--valid-fraction", help="fraction of demos in the validation split"),
    perturb: Optional[List[str]] = typer.Option(None, "--perturb", "-p",
                                                help="recovery demonstrations (extension): run some seeds under this "
                                                     "perturbation, as rollout's -p (e.g. snatch); repeatable"),
    perturb_fraction: float = typer.Option(0.25, "--perturb-fraction",
                                           help="fraction of the seeds run under --perturb (chosen by seed)"),
    router_fraction: float = typer.Option(0.0, "--router-fraction",
                                          help="fraction of the training demos held out from the experts "
                                               "(mask/train_router), for a learned router to fit on windows its "
                                               "experts never trained on; 0: none"),
    force: bool = force_option("the dataset"),
) -> None:
    """Run the scripted expert and write its successful episodes as a dataset."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from consensus_cli.data.dataset import write_dataset
    from consensus_cli.sim import canonical_task
    from consensus_cli.sim.collect import collect_demos

    from consensus_cli.procs import cap_workers

    name = canonical_task(task)
    check_output(out, force, "--out", what="dataset (.h5)")
    for opt, value in (("--valid-fraction", valid_fraction), ("--router-fraction", router_fraction)):
        if not 0.0 <= value < 1.0:  # before the collection, not after it
            raise ConsensusError(f"{opt} must be in [0, 1), got {value}")
    workers = cap_workers(workers, episodes, what="episodes to collect")  # before the progress bar
    console = Console(stderr=True)
    with Progress(TextColumn("collect"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[note]}"),
                  TimeElapsedColumn(), console=console, transient=True) as prog:
        bar = prog.add_task("collect", total=episodes, note="")
        stats = {"ok": 0, "fail": 0}

        def tick(s: int, ok: bool) -> None:
            stats["ok" if ok else "fail"] += 1
            prog.update(bar, completed=min(stats["ok"], episodes), note=f"seed {s}, {stats['fail']} failed")

        res = collect_demos(name, episodes, seed, workers=workers, progress=tick, perturbations=perturb,
                            perturb_fraction=perturb_fraction,
                            name=flags(perturbations="--perturb"))
    write_dataset(out, res.episodes, task=name, env_args=res.env_args, valid_fraction=valid_fraction, seed=seed,
                  router_fraction=router_fraction)
    steps = sum(len(e) for e in res.episodes)
    times = [e.attrs["completion_time_s"] for e in res.episodes]
    typer.echo(
        f"wrote {out}: {len(res.episodes)} demonstrations, {steps} steps, task {name}, seeds "
        f"{res.tried[0]}..{res.tried[-1]} ({len(res.failed)} failed and skipped), "
        f"mean completion {sum(times) / len(times):.1f} s simulated"
    )
    if perturb:
        rec = res.env_args["recovery_perturbations"]
        typer.echo(f"recovery demonstrations: {rec['kept_perturbed']} of {len(res.episodes)} ran under {', '.join(perturb)}")
    data = "" if out == DEFAULT_DATA else f" --data {out}"
    next_step(f"consensus train-expert --modality rgb{data} --out rgb.st")


def render(
    task: Task = typer.Option("occluded-marker", "--task", metavar="TASK", help=f"Task to render: {TASK_NAMES}."),
    seed: int = typer.Option(3, "--seed", help="Seed of the scene (object placement)."),
    out: Path = typer.Option(Path("frame.png"), "--out", "-o", help="PNG to write"),
    steps: int = typer.Option(0, "--steps", help="scripted-expert steps to run before rendering"),
    force: bool = force_option("the PNG"),
) -> None:
    """Write one composite frame: third-person view, both cameras, both tactile images."""
    from consensus_cli.sim.render import render_task_frame

    check_output(out, force, "--out", what="PNG")

    frame = render_task_frame(task, seed, out, steps=steps, name=flag)
    typer.echo(f"wrote {out} ({frame.shape[1]}x{frame.shape[0]})")


def rollout(
    policy: str = typer.Argument("policy.json", help="manifest (.json) or expert file (.st); 'scripted' for the scripted expert"),
    task: Optional[Task] = typer.Option(None, "--task", metavar="TASK",
                                        help=f"{TASK_NAMES}; defaults to the task the policy was trained on"),
    episodes: int = typer.Option(50, "--episodes", "-n", help="Episodes to run, on seeds --seed, --seed+1, ..."),
    seed: int = typer.Option(1000, "--seed", help="first evaluation seed (must not overlap the training data's seeds)"),
    perturb: List[str] = typer.Option([], "--perturb", "-p",
                                      help="perturbation spec, repeatable: snatch[@N], occlude-camera:rgb_left@20, "
                                           "reposition, tactile-noise:0.1, camera-noise:0.05; sensor faults "
                                           "camera-nan|camera-frozen|camera-black:rgb_left@N, "
                                           "tactile-nan|tactile-frozen|tactile-dead:left@N"),
    video: Optional[Path] = typer.Option(None, "--video", help="write an mp4 of the first --video-episodes episodes"),
    video_episodes: int = typer.Option(1, "--video-episodes", help="With --video: how many episodes it shows."),
    workers: int = typer.Option(1, "--workers", "-j",
                                help="envs stepped in lockstep, each in its own process, with the policy's chunks "
                                     "batched across them (same per-seed results as 1, the serial reference; more envs than "
                                     "cores, e.g. 4 on 2, keep the cores busy while chunks are sampled); "
                                     "the scripted expert runs whole episodes in that many processes; "
                                     "-p reposition always runs serially; capped at 2 per CPU and the episodes"),
    out: Path = typer.Option(Path("results.json"), "--out", "-o",
                             help="results JSON (summary and per episode); with --shard, {shard} in it becomes IofN"),
    device: str = typer.Option("auto", "--device", help="where the policy runs (the envs stay on the CPU): " + DEVICE_HELP
                               + " Under torchrun each process takes its own GPU."),
    shard: Optional[str] = typer.Option(None, "--shard",
                                        help="I/N: run shard I (0-based) of N, a contiguous block of the seeds; "
                                             "auto: I/N from RANK/WORLD_SIZE (torchrun) or the SLURM array; "
                                             "join the shards with `consensus merge`"),
    time_limit: Optional[float] = typer.Option(None, "--time-limit",
                                               help="episode time limit in simulated seconds \\[default: the task's]"),
    force: bool = force_option("the results JSON (and --video)"),
    health_check: bool = typer.Option(False, "--health-check",
                                      help="drop an expert whose sensor stream goes NaN, frozen or black, per chunk "
                                           "(docs/extensions.md); the results list the fault events"),
    health_frozen_steps: Optional[int] = typer.Option(None, "--health-frozen-steps",
                                                      help="with --health-check: identical readings in a row that "
                                                           "make a stream frozen \\[default: 10]"),
) -> None:
    """Evaluate a policy in simulation: success rate (95% Wilson CI), completion time, sub-task rates."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from consensus_cli.fileio import write_json_atomic

    from consensus_cli.evaluation.rollout import run_rollouts, write_video
    from consensus_cli.sim.perturbations import parse_perturbations

    from consensus_cli.evaluation.rollout import check_seed_overlap
    from consensus_cli.evaluation.shards import eval_device, parse_shard, rollout_result, shard_out, shard_record, shard_seeds

    perts = parse_perturbations(perturb)  # fail fast on a bad spec, before loading anything
    from consensus_cli.policy.health import health_from_options

    health = health_from_options(health_check, health_frozen_steps,
                                 name=flags(frozen_steps="--health-frozen-steps"))
    if health is not None and policy == "scripted":
        raise ConsensusError("--health-check watches a composed policy's experts; the scripted expert has none: drop it")
    the_shard = parse_shard(shard, name=flag)
    out = shard_out(out, the_shard, auto=str(shard).strip().lower() == "auto",
                    name=flags(path="--out"))
    check_output(out, force, "--out", what="results JSON")
    if video is not None:
        check_output(video, force, "--video", what="video (.mp4)")
    if episodes < 1:
        raise ConsensusError(f"--episodes must be >= 1, got {episodes}")
    from consensus_cli.procs import cap_workers

    cap_workers(workers, episodes, quiet=True)  # 0 or less: one line now; the runner caps (and says so)
    if time_limit is not None and not time_limit > 0:
        raise ConsensusError(f"--time-limit must be > 0 simulated seconds, got {time_limit}")
    if the_shard is not None and any(pz.kind == "reposition" for pz in perts):
        raise ConsensusError("-p reposition couples consecutive episodes, so a shard cannot reproduce its part of "
                             "the unsharded run: run it without --shard")
    run_seed, run_episodes = (seed, episodes) if the_shard is None else shard_seeds(seed, episodes, the_shard, name=flag)
    dev = eval_device(device)  # a missing GPU is one line before any file is read
    if policy == "scripted":
        from consensus_cli.sim import canonical_task, scripted_expert

        pol_task, train_seeds = canonical_task(task or "occluded-marker"), None
        factory = functools.partial(scripted_expert, pol_task)
        dev_used = "cpu"  # no network
    else:
        check_input(policy, "policy", "manifest (.json) or expert file (.st)")
        from consensus_cli.policy.composed import load_policy

        loaded = load_policy(policy, device=dev)  # in this process; lockstep env workers stay on the CPU
        loaded.health = health
        pol_task, train_seeds = getattr(loaded, "task", None), getattr(loaded, "train_seeds", None)
        factory, dev_used = None, str(dev)
    use_task = task or pol_task
    if not use_task:
        raise ConsensusError(f"the policy does not say which task it was trained on: pass --task (one of {TASK_NAMES})")
    check_seed_overlap(range(seed, seed + episodes), train_seeds, name=flag)  # the whole run's seeds: every shard refuses alike
    env_kwargs = {} if time_limit is None else {"time_limit_s": float(time_limit)}
    console = Console(stderr=True)
    with Progress(TextColumn("rollout"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[note]}"),
                  TimeElapsedColumn(), console=console, transient=True) as prog:
        bar = prog.add_task("rollout", total=None, note="chunks")  # one advance per policy chunk
        done = {"n": 0, "ok": 0}

        def tick(r) -> None:
            done["n"] += 1
            done["ok"] += int(r.success)
            prog.update(bar, note=f"chunks; {done['n']}/{run_episodes} episodes, {done['ok']} succeeded")

        def chunk(advance: int = 0, total: int | None = None) -> None:
            prog.update(bar, advance=advance, total=total)

        if policy != "scripted":  # workers > 1: lockstep, the one policy in this process (on --device)
            summary, frames = run_rollouts(loaded, task=use_task, episodes=run_episodes, seed=run_seed,
                                           perturbations=perturb, workers=workers, train_seeds=train_seeds,
                                           env_kwargs=env_kwargs, video_episodes=video_episodes if video else 0,
                                           progress=tick, chunk_progress=chunk)
        else:
            summary, frames = run_rollouts(policy_factory=factory, task=use_task, episodes=run_episodes, seed=run_seed,
                                           perturbations=perturb, workers=workers, train_seeds=train_seeds,
                                           env_kwargs=env_kwargs, video_episodes=video_episodes if video else 0,
                                           progress=tick, chunk_progress=chunk)
    result = rollout_result(summary, policy)
    if the_shard is not None:
        result["shard"] = shard_record(the_shard, seed, episodes, policy, dev_used)
    write_json_atomic(out, result)
    if video:
        write_video(video, frames)
    part = "" if the_shard is None else f", shard {the_shard} of seeds {seed}..{seed + episodes - 1}"
    table = Table(title=f"{policy} on {result['task']} ({result['episodes']} episodes, seeds {run_seed}.."
                        f"{run_seed + run_episodes - 1}{part})")
    table.add_column("metric")
    table.add_column("value", justify="right")
    lo, hi = result["success_ci95"]
    table.add_row("success rate", f"{result['success_rate']:.2f}  [{lo:.2f}, {hi:.2f}] 95% Wilson")
    table.add_row("mean completion time", f"{result['mean_completion_time_s']:.1f} s (failures = {result['time_limit_s']:.0f} s)")
    for k, v in result["subtask_rates"].items():
        table.add_row(f"  {k}", f"{v:.2f}")
    if result["perturbations"]:
        table.add_row("perturbations", ", ".join(result["perturbations"]))
    if "sensor_faults" in result:
        sf = result["sensor_faults"]
        table.add_row("sensor faults", f"{sf['episodes_with_faults']}/{sf['episodes_checked']} episodes"
                      + "".join(f", {k} x{v}" for k, v in sf["faults"].items())
                      + (f", {sf['fail_safe_episodes']} held (fail-safe)" if sf["fail_safe_episodes"] else ""))
    Console().print(table)
    typer.echo(f"wrote {out}" + (f" and {video}" if video else ""))
    compare = f"consensus compare {out} vs <other rollout>.json"
    if the_shard is not None:
        next_step(f"consensus merge <the {the_shard.count} shards' files> --out <merged>.json")
        return
    next_step(compare if policy == "scripted" else f"consensus importance {policy} --noise-sigma 0.1   |   {compare}")


def merge(
    shards: List[Path] = typer.Argument(..., help="the shards: rollout result files (`rollout --shard I/N --out ...`) "
                                                  "or importance folders (`importance --shard I/N --out ...`)"),
    out: Path = typer.Option(..., "--out", "-o", help="the merged rollout JSON, or the merged importance folder"),
    force: bool = force_option("the merged file (or folder)"),
) -> None:
    """Join the shards of one sharded rollout (or importance) run into exactly the file(s) one unsharded run writes."""
    from consensus_cli.evaluation.importance import merge_importance
    from consensus_cli.evaluation.shards import merge_kind, merge_rollouts
    from consensus_cli.fileio import write_json_atomic

    for s in shards:
        check_input(s, "shard", "shard's file or folder", folder=s.is_dir())
    kind = merge_kind(shards)
    if kind == "importance":
        check_output(out, force, "--out", what="merged importance folder", folder=True,
                     exists_ok=not (out / "importance.json").exists())
        summary = merge_importance(shards, out)
        typer.echo(f"wrote {out}/importance.csv, importance.png, importance.json: {len(shards)} shards, "
                   f"{summary['n_rows']} rows")
        next_step(f"open {out}/importance.png")
        return
    check_output(out, force, "--out", what="merged rollout JSON")
    result = merge_rollouts(shards)
    write_json_atomic(out, result)
    lo, hi = result["success_ci95"]
    typer.echo(f"wrote {out}: {len(shards)} shards, {result['episodes']} episodes (seeds {result['seeds'][0]}.."
               f"{result['seeds'][1] - 1}), success rate {result['success_rate']:.2f} [{lo:.2f}, {hi:.2f}]")
    next_step(f"consensus compare {out} vs <other rollout>.json")


def register(app: typer.Typer) -> None:
    """Add the simulation commands to `app`."""
    app.command("collect", context_settings=CONTEXT)(guarded(collect))
    app.command("render", context_settings=CONTEXT)(guarded(render))
    app.command("rollout", context_settings=CONTEXT)(guarded(rollout))
    app.command("merge", context_settings=CONTEXT)(guarded(merge))
