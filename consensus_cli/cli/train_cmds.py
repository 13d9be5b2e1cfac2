"""`train-expert` and `inspect`."""

from __future__ import annotations

import contextlib
import os
import shlex
import sys
from pathlib import Path
from typing import Optional

import typer

from consensus_cli.cli.common import (CONTEXT, DEFAULT_DATA, Fusion, Precision, Size, Views, console, flag, flags,
                                      force_option, guarded, next_step, out, parse_csv)
from consensus_cli.devices import DEVICE_HELP, PRECISION_HELP
from consensus_cli.errors import ConsensusError
from consensus_cli.fileio import check_input, check_output

def torchrun_help(command: str) -> str:
    return ("Several GPUs or machines: run it under torchrun (data parallel, --batch-size is the global batch), "
            f"e.g. torchrun --nproc-per-node 4 -m consensus_cli {command} ...; several machines: add torchrun's "
            "--nnodes N --node-rank I --rdzv-endpoint HOST:PORT on each (docs/gpu-and-clusters.md).")


def resume_command(argv: list[str] | None = None) -> str:
    """The command line that continues this one: the same arguments with --resume (under torchrun: with torchrun's
    own options, which this process cannot see)."""
    args = list(sys.argv[1:] if argv is None else argv)
    if "--resume" not in args:
        args.append("--resume")
    prog = "consensus" if int(os.environ.get("WORLD_SIZE", "1") or 1) <= 1 else "torchrun <the same torchrun options> -m consensus_cli"
    return f"{prog} {shlex.join(args)}"


def parse_match_params(text: str) -> int:
    """--match-params: a parameter count, or expert files whose parameters it sums."""
    text = text.strip()
    if text.replace("_", "").replace(",", "").isdigit():  # 7157936, 7_157_936 or 7,157,936
        return int(text.replace("_", "").replace(",", ""))
    files = parse_csv(text)
    if not files:
        raise ConsensusError("--match-params is empty: give a parameter count or expert files, e.g. rgb.st,tac.st")
    for f in files:
        check_input(Path(f), "--match-params", "expert file (.st) or a parameter count")
    from consensus_cli.training.train_expert import file_parameters

    return file_parameters(files)


@contextlib.contextmanager
def resumable_exit():
    """Around a training command: Ctrl-C, once the trainer saved its state, is one line saying where and the exact
    command that resumes it, and exit code 130 (the shell's code for SIGINT)."""
    try:
        yield
    except KeyboardInterrupt as e:
        from consensus_cli.training.trainer import TrainingInterrupted

        if not isinstance(e, TrainingInterrupted):
            raise
        if e.main:
            typer.echo(f"{e}; resume with: {resume_command()}", err=True)
        raise typer.Exit(code=130) from None


def register(app: typer.Typer) -> None:
    app.command("train-expert", help="Train one modality expert (K diffusion sub-policies) into a .st file. "
                + torchrun_help("train-expert"), context_settings=CONTEXT)(guarded(train_expert_cmd))
    app.command("inspect", help="Show an expert file, router file, manifest or dataset as a table.",
                context_settings=CONTEXT)(guarded(inspect_cmd))


def train_expert_cmd(
    modality: str = typer.Option(..., "--modality", "-m", help="rgb, tactile, pointcloud, features, or e.g. rgb+tactile with --fusion."),
    data: Path = typer.Option(DEFAULT_DATA, "--data", help="Demonstration dataset (HDF5)."),
    out_path: Optional[Path] = typer.Option(None, "--out", "-o", help="Expert file to write \\[default: <modality>.st]."),
    size: Size = typer.Option("small", help="Network size."),
    subpolicies: int = typer.Option(2, "--subpolicies", "-K", help="Sub-policies K per expert (fusion baselines: 1)."),
    views: Views = typer.Option("modality", help="'modality': each sub-policy its own view; 'init': same input, other init."),
    fusion: Fusion = typer.Option("none", help="Baselines over joined modalities: concat or moe (none: one modality)."),
    obs_keys: Optional[str] = typer.Option(None, "--obs-keys", help="Comma-separated subset of the modality's keys."),
    state_fields: Optional[str] = typer.Option(None, "--state-fields", help="Robot-state fields to read, comma-separated, "
                                               "from ee_pos, ee_rot6d, gripper_width, joints \\[default: all]."),
    steps: Optional[int] = typer.Option(None, help="Optimizer steps \\[default: 600 unless --epochs]."),
    epochs: Optional[int] = typer.Option(None, help="Passes over the training windows (instead of --steps)."),
    batch_size: int = typer.Option(32, "--batch-size", help="Training windows per optimizer step."),
    lr: float = typer.Option(3e-4, help="AdamW learning rate (cosine schedule with warm-up)."),
    noise_draws: int = typer.Option(1, "--noise-draws", help="(noise, step) draws per window, the observation encoded "
                                    "once: more denoising targets per step for little extra time on images."),
    camera_dropout: float = typer.Option(0.0, "--camera-dropout", help="Probability that a training window loses one "
                                         "camera (all its frames black), so the expert learns to act on the other; 0: off."),
    tactile_noise: float = typer.Option(0.0, "--tactile-noise", help="Gaussian noise on the tactile pads of each "
                                        "training window, its level drawn from U(0, SIGMA): a sensor's noise floor, so "
                                        "noise is not read as touch; 0: off. Extension."),
    seed: int = typer.Option(0, help="Seed of the initialization, the batches and the noise (same seed, same expert)."),
    device: str = typer.Option("auto", "--device", help=DEVICE_HELP + " Under torchrun each process takes its own GPU."),
    precision: Precision = typer.Option("fp32", "--precision", help=PRECISION_HELP),
    resume: bool = typer.Option(False, "--resume", help="Continue from <out>.state (saved during training), also under "
                                "torchrun; replaces --out."),
    action_stats: Optional[Path] = typer.Option(None, "--action-stats", help="Dataset or expert whose action normalization to use (to compose experts trained on different data)."),
    match_params: Optional[str] = typer.Option(None, "--match-params", metavar="N|FILES",
                                               help="Scale every width so the expert has N parameters, or as many as "
                                                    "these expert files together (comma-separated, e.g. the "
                                                    "composition's rgb.st,tac.st), within 10%: a parameter-matched "
                                                    "baseline."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    force: bool = force_option("the expert file"),
):
    from consensus_cli.devices import check_device_options
    from consensus_cli.training import distributed
    from consensus_cli.training.train_expert import ExpertOptions, train_expert

    check_device_options(device, precision)  # the device first: a missing GPU is one line before any file is read
    ExpertOptions(modality, subpolicies, size, views, fusion, tuple(parse_csv(state_fields)), camera_dropout,
                  tactile_noise).check(name=flags(K="--subpolicies"))  # before any file
    from consensus_cli.training.trainer import TrainConfig  # torch: not at CLI start-up

    tcfg = TrainConfig(steps=600 if steps is None and epochs is None else steps, epochs=epochs, batch_size=batch_size,
                       lr=lr, seed=seed, device=device, precision=precision, noise_draws=noise_draws)
    tcfg.check(name=flag)
    out_path = out_path or Path(f"{modality.replace('+', '_')}.st")
    check_input(data, "--data", "dataset (.h5)")
    if action_stats is not None:
        check_input(action_stats, "--action-stats", "dataset or expert file")
    check_output(out_path, force or resume, "--out", what="expert file (.st)", replace_hint="--force (or --resume)")
    parameters = None if match_params is None else parse_match_params(match_params)
    with resumable_exit(), distributed.session():
        expert, result = train_expert(data, modality, out_path, size=size, num_subpolicies=subpolicies, views=views,
                                      fusion=fusion, obs_keys=parse_csv(obs_keys) or None,
                                      state_fields=parse_csv(state_fields) or None, train_cfg=tcfg,
                                      camera_dropout=camera_dropout, tactile_noise=tactile_noise,
                                      action_stats=action_stats, resume=resume, console=console, show_progress=not quiet,
                                      parameters=parameters)
        world = distributed.current_world()
    if not world.is_main:
        return  # rank 0 wrote the file and reports it
    from consensus_cli.networks import count_parameters
    val = "-" if result.val_loss is None else f"{result.val_loss:.4f}"
    out.print(f"wrote {out_path}: {modality} expert, K={len(expert.subpolicies)}, {count_parameters(expert):,} parameters, "
              f"{result.steps} steps, train loss {result.train_loss:.4f}, val loss {val}, {result.samples_per_s:.0f} samples/s"
              + ("" if parameters is None else f" (matched to {parameters:,})")
              + f" on {tcfg.device}" + (f" x {world.size} processes" if world.distributed else "")
              + ("" if tcfg.precision == "fp32" else f" ({tcfg.precision})"))
    state = Path(str(out_path) + ".state")
    if state.is_file():
        out.print(f"kept {state} ({state.stat().st_size / 2**20:.0f} MiB): the optimizer state, to train on with "
                  f"--resume and more --steps; delete it when done")
    next_step(f"consensus compose {out_path} <other>.st --weights 0.5,0.5   (or: consensus rollout {out_path})")


def inspect_cmd(path: Path = typer.Argument(..., help="A .st expert/router file, a manifest .json or a dataset .h5.")):
    from consensus_cli.inspect import inspect_path

    check_input(path, "inspect", "expert, router, manifest or dataset file")

    out.print(inspect_path(path))
