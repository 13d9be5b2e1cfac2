"""`compose` (bind expert files into a manifest) and `train` (joint consensus training)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from consensus_cli.cli.common import (CONTEXT, DEFAULT_DATA, JointRouter, Precision, RouterWindows, Sampler, Size, Storage, Variant, Views,
                                      alias, console, flag, force_option, guarded, next_step, out, parse_csv)
from consensus_cli.cli.train_cmds import resumable_exit, torchrun_help
from consensus_cli.devices import DEVICE_HELP, PRECISION_HELP
from consensus_cli.errors import ConsensusError
from consensus_cli.fileio import check_input, check_output


def register(app: typer.Typer) -> None:
    app.command("compose", help="Bind expert files into a manifest with manual weights or a (learned) router.",
                context_settings=CONTEXT)(guarded(compose_cmd))
    app.command("pack", help="Copy manifests and every file they name into one folder to share (experts "
                "optionally as float16).", context_settings=CONTEXT)(guarded(pack_cmd))
    app.command("train", help="Train several modality experts and their router jointly on the composed loss. "
                + torchrun_help("train"), context_settings=CONTEXT)(guarded(train_cmd))


def _sampler(sampler: str, steps: int, eta: float):
    from consensus_cli.diffusion import SamplerConfig

    try:
        return SamplerConfig(sampler, steps, eta if sampler == "ddim" else 0.0)
    except ValueError as e:
        raise ConsensusError(str(e)) from None


def compose_cmd(
    experts: List[Path] = typer.Argument(..., help="Expert files (.st) to compose."),
    weights: Optional[str] = typer.Option(None, help="Manual consensus weights, e.g. 0.5,0.5, or 'equal'."),
    router: Optional[str] = typer.Option(None, help="'learned' to train a router on --data, or a router file to bind."),
    variant: Variant = typer.Option("modality", help="Router variant: modality (paper), subpolicy (public code), timestep."),
    data: Path = typer.Option(DEFAULT_DATA, help="Dataset for --router learned."),
    out_path: Path = typer.Option(Path("policy.json"), "--out", "-o", help="Manifest to write (--router learned: "
                                  "also <out>.router.st)."),
    sampler: Sampler = typer.Option("ddim", help="Denoising sampler of the composed policy."),
    sampler_steps: int = typer.Option(16, "--sampler-steps", help="Denoising steps for ddim (ddpm runs all)."),
    eta: float = typer.Option(0.0, "--eta", help="ddim stochasticity: 0 deterministic, 1 ancestral (see diffusion/samplers.py)."),
    n_action_steps: int = typer.Option(8, "--n-action-steps", help="Actions executed per sampled chunk."),
    action_stats: Optional[Path] = typer.Option(None, "--action-stats", help="Dataset or expert whose action normalization all experts share."),
    prior: Optional[Path] = typer.Option(None, "--prior", help="State expert (train-expert --modality state) divided out of the product: "
                                         "eps = (1+c) sum_i w_i eps_i - c eps_state, c = strength (N-1). Extension, not the paper's."),
    prior_strength: float = typer.Option(1.0, "--prior-strength", help="lambda in [0, 1] for --prior (1: Bayes' rule at equal weights)."),
    gate_silent: bool = typer.Option(False, "--gate-silent", help="Leave an expert out of a chunk while all its own inputs "
                                     "are exactly zero (tactile before contact); the other weights renormalize. With "
                                     "--router learned the router is trained under the gate. Extension."),
    gate_threshold: float = typer.Option(0.0, "--gate-threshold", help="--gate-silent: silent means no own input "
                                         "exceeds this magnitude (raw units: tactile pads read [0, 1]), so a noise "
                                         "floor does not open the gate; 0: exactly zero."),
    gate_closed_width: float = typer.Option(0.0, "--gate-closed-width", help="--gate-silent: never gate a tactile "
                                            "expert while the gripper is closed below this width (m): silent pads "
                                            "in a closed grip mean an empty grasp. 0: off."),
    gate_dead_camera: bool = typer.Option(False, "--gate-dead-camera", help="--gate-silent: an expert that reads "
                                          "images also sits out while any one of its cameras is black (covered or "
                                          "dead), so a one-camera expert can stand in for a two-camera one."),
    camera_dropout: float = typer.Option(0.0, "--camera-dropout", help="--router learned: training windows lose one "
                                         "camera at this rate, as train-expert --camera-dropout. Extension."),
    tactile_noise: float = typer.Option(0.0, "--tactile-noise", help="--router learned: training windows' pads get "
                                        "noise up to this level, as train-expert --tactile-noise. Extension."),
    router_windows: RouterWindows = typer.Option("router", "--router-windows",
                                                 help="--router learned: 'router' fits on the demos the dataset holds "
                                                      "out from the experts (collect --router-fraction) where it has "
                                                      "them, else on every training demo; 'all': every training demo."),
    steps: int = typer.Option(300, help="Router training steps (--router learned)."),
    batch_size: int = typer.Option(32, "--batch-size", help="Router training windows per step (--router learned)."),
    lr: float = typer.Option(1e-3, help="Router learning rate."),
    seed: int = typer.Option(0, help="Seed of the router training (--router learned)."),
    device: str = typer.Option("auto", "--device", help="--router learned: where the router trains: " + DEVICE_HELP),
    precision: Precision = typer.Option("fp32", "--precision", help="--router learned: " + PRECISION_HELP),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    force: bool = force_option("the manifest (and its router file)"),
):
    from consensus_cli.policy.composed import SilenceGate
    from consensus_cli.policy.manifest import check_compose_options
    from consensus_cli.training.compose import compose

    if (weights is None) == (router is None):
        raise ConsensusError("give exactly one of --weights (e.g. 0.5,0.5 or equal) and --router (learned or a file)")
    check_compose_options(len(experts))  # the number of experts, before any file is read
    if router == "learned":
        from consensus_cli.devices import check_device_options

        check_device_options(device, precision)  # the device first: a missing GPU is one line before any file is read
    for e in experts:
        check_input(e, "expert", "expert file (.st)")
    for option, path in (("--prior", prior), ("--action-stats", action_stats),
                         ("--router", None if router in (None, "learned") else Path(router)),
                         ("--data", data if router == "learned" else None)):
        if path is not None:
            check_input(path, option, "file")
    check_output(out_path, force, "--out", what="manifest (.json)")
    tcfg = None
    if router == "learned":
        check_output(out_path.with_suffix(".router.st"), force, "--out", what="router file (.router.st)")
        from consensus_cli.training.trainer import TrainConfig  # torch: not at CLI start-up

        # the device first: a missing GPU is one line before any file is read
        tcfg = TrainConfig(steps=steps, batch_size=batch_size, lr=lr, seed=seed, device=device, precision=precision)
        tcfg.check(name=flag)
    from consensus_cli.data.augment import Augmentation

    Augmentation.from_options(camera_dropout, tactile_noise, name=flag)
    gate = SilenceGate.from_options(gate_silent, gate_threshold, gate_closed_width, gate_dead_camera, name=flag)
    c = compose(experts, out_path, weights=weights, router=router, data=data, variant=getattr(variant, "value", variant),
                sampler=_sampler(sampler, sampler_steps, eta), n_action_steps=n_action_steps,
                action_stats=action_stats, prior=prior, prior_strength=prior_strength, gate=gate, train_cfg=tcfg,
                camera_dropout=camera_dropout, tactile_noise=tactile_noise,
                router_windows=getattr(router_windows, "value", router_windows), console=console,
                show_progress=not quiet, name=flag)
    for note in c.notes:
        out.print(f"[yellow]note:[/yellow] {note}")
    if c.weights_normalized:
        out.print(f"weights normalized to sum to one: {', '.join(f'{v:.4g}' for v in c.weights)}")
    files, desc = c.experts, c.describe()
    if c.router_result is not None:
        from consensus_cli.training.train_composed import DEAD_ROUTER_SPREAD

        spread = c.router_result.extra.get("weight_spread") or []
        if spread and max(spread) < DEAD_ROUTER_SPREAD:
            console.print(f"[yellow]warning: the router's weights do not depend on the observation (spread "
                          f"{max(spread):.1e}): it is a constant weighting: too few --steps, or a hidden layer killed by too high a --lr (try 1e-3).[/]")
    if prior is not None:
        desc += f"; prior {prior} at strength {prior_strength:g}"
    if gate is not None:
        desc += "; " + gate.describe()
    out.print(f"wrote {out_path}: {len(files)} experts ({', '.join(f.modality for f in files)}), {desc}")
    next_step(f"consensus rollout {out_path}   |   consensus importance {out_path} --noise-sigma 0.1")


def pack_cmd(
    manifests: List[Path] = typer.Argument(..., help="Manifests (.json) to pack; files they share are written once."),
    out_dir: Path = typer.Option(..., "--out", "-o", help="Folder to write the manifests and their files into."),
    storage: Storage = typer.Option("fp16", "--storage", help="Expert weights: fp16 halves the files (normalization "
                                    "stats stay fp32; weights are upcast on load), fp32 copies them exactly."),
    force: bool = force_option("files in --out"),
):
    from consensus_cli.policy.pack import pack

    for m in manifests:
        check_input(m, "manifest", "manifest (.json)")
    check_output(out_dir, force, "--out", what="folder", folder=True,
                 exists_ok=out_dir.is_dir() and not any(out_dir.iterdir()))  # an empty folder is no output yet
    result = pack(manifests, out_dir, storage=getattr(storage, "value", storage))
    out.print(f"wrote {len(result.manifests)} manifests and {len(result.files)} files to {out_dir} "
              f"({result.total_bytes / 1e6:.1f} MB, experts as {storage})")
    next_step(f"consensus rollout {result.manifests[0]}")


def train_cmd(
    modalities: str = typer.Option(..., "--modalities", help="Comma-separated modalities, e.g. rgb,tactile."),
    data: Path = typer.Option(DEFAULT_DATA, "--data", help="Demonstration dataset (HDF5)."),
    out_dir: Path = typer.Option(Path("run"), "--out", "-o", help="Folder for the expert files, router and manifest."),
    out_dir_old: Optional[Path] = typer.Option(None, "--out-dir", hidden=True, help="Old spelling of --out."),
    router: JointRouter = typer.Option("learned", help="learned (router trained jointly) or equal (fixed equal weights)."),
    variant: Variant = typer.Option("modality", help="Router variant: modality, subpolicy, timestep."),
    expert_loss_weight: float = typer.Option(1.0, "--expert-loss-weight", help="Weight of each expert's own loss (0 = public code)."),
    size: Size = typer.Option("small", help="Network size of every expert."),
    subpolicies: int = typer.Option(2, "--subpolicies", "-K", help="Sub-policies K per expert."),
    views: Views = typer.Option("modality", help="'modality': each sub-policy its own view; 'init': same input, other init."),
    steps: Optional[int] = typer.Option(None, help="Optimizer steps \\[default: 600 unless --epochs]."),
    epochs: Optional[int] = typer.Option(None, help="Passes over the training windows (instead of --steps)."),
    batch_size: int = typer.Option(32, "--batch-size", help="Training windows per optimizer step."),
    lr: float = typer.Option(3e-4, help="AdamW learning rate (cosine schedule with warm-up)."),
    seed: int = typer.Option(0, help="Seed of the initialization, the batches and the noise."),
    noise_draws: int = typer.Option(1, "--noise-draws", help="(noise, step) draws per window, each observation encoded once."),
    device: str = typer.Option("auto", "--device", help=DEVICE_HELP + " Under torchrun each process takes its own GPU."),
    precision: Precision = typer.Option("fp32", "--precision", help=PRECISION_HELP),
    resume: bool = typer.Option(False, "--resume", help="Continue from <out>/train.state (saved during "
                                "training) with more --steps, also under torchrun."),
    sampler: Sampler = typer.Option("ddim", help="Denoising sampler written into the manifest."),
    sampler_steps: int = typer.Option(16, "--sampler-steps", help="Denoising steps for ddim (ddpm runs all)."),
    eta: float = typer.Option(0.0, "--eta", help="ddim stochasticity: 0 deterministic, 1 ancestral."),
    init: Optional[str] = typer.Option(None, "--init", help="Comma-separated expert files, one per modality in the "
                                       "order of --modalities, to start from (fine-tune separately trained experts "
                                       "together); --size, -K, --views and --state-fields then come from the files."),
    state_fields: Optional[str] = typer.Option(None, "--state-fields", help="Robot-state fields every expert reads, "
                                               "comma-separated, as for train-expert \\[default: all]."),
    gate_silent: bool = typer.Option(False, "--gate-silent", help="Train under the silence gate and write it into "
                                     "the manifest (see compose --gate-silent). Extension."),
    gate_threshold: float = typer.Option(0.0, "--gate-threshold", help="--gate-silent: the gate's threshold, as "
                                         "compose --gate-threshold."),
    gate_closed_width: float = typer.Option(0.0, "--gate-closed-width", help="--gate-silent: as compose "
                                            "--gate-closed-width."),
    gate_dead_camera: bool = typer.Option(False, "--gate-dead-camera", help="--gate-silent: as compose "
                                          "--gate-dead-camera."),
    camera_dropout: float = typer.Option(0.0, "--camera-dropout", help="Training windows lose one camera at this "
                                         "rate, as train-expert --camera-dropout. Extension."),
    tactile_noise: float = typer.Option(0.0, "--tactile-noise", help="Training windows' pads get noise up to this "
                                        "level, as train-expert --tactile-noise. Extension."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    force: bool = force_option("a finished run in the folder (its manifest)"),
):
    out_dir = alias(out_dir_old, out_dir)
    from consensus_cli.devices import check_device_options

    check_device_options(device, precision)  # the device first: a missing GPU is one line before any file is read
    check_input(data, "--data", "dataset (.h5)")
    check_output(out_dir, True, "--out", what="run", folder=True)
    check_output(out_dir / "policy.json", force or resume, "--out", what="manifest",
                 replace_hint="--force (or --resume)")
    from consensus_cli.policy.composed import SilenceGate
    from consensus_cli.training import distributed
    from consensus_cli.training.train_composed import train_joint

    gate = SilenceGate.from_options(gate_silent, gate_threshold, gate_closed_width, gate_dead_camera, name=flag)
    from consensus_cli.data.augment import Augmentation

    Augmentation.from_options(camera_dropout, tactile_noise, name=flag)
    if steps is None and epochs is None:
        steps = 600
    from consensus_cli.training.trainer import TrainConfig  # torch: not at CLI start-up

    tcfg = TrainConfig(steps=steps, epochs=epochs, batch_size=batch_size, lr=lr, seed=seed, device=device,
                       precision=precision, noise_draws=noise_draws)
    tcfg.check(name=flag)
    with resumable_exit(), distributed.session():
        manifest, result = train_joint(data, parse_csv(modalities), out_dir, router=router, variant=variant,
                                       expert_loss_weight=expert_loss_weight, size=size, num_subpolicies=subpolicies,
                                       views=views, train_cfg=tcfg, sampler=_sampler(sampler, sampler_steps, eta),
                                       console=console, show_progress=not quiet,
                                       init=parse_csv(init) if init is not None else None,
                                       state_fields=parse_csv(state_fields) or None, gate=gate,
                                       camera_dropout=camera_dropout, tactile_noise=tactile_noise, resume=resume,
                                       name=flag)
        world = distributed.current_world()
    if not world.is_main:
        return  # rank 0 wrote the files and reports them
    out.print(f"wrote {out_dir}/: one .st per expert, {'policy.router.st, ' if router == 'learned' else ''}{manifest.name} "
              f"({result.steps} steps, val loss {result.val_loss:.4f})")
    next_step(f"consensus rollout {manifest}")
