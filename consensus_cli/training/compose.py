"""`compose`: bind expert files into a manifest, with manual weights, a router file, or a router learned here.

The one implementation behind ``consensus compose``, the recipes' compose steps and
``consensus_cli.compose``: it checks the experts against each other and the options against the experts
before anything is trained or written, and returns what it did for the caller to report.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from consensus_cli.errors import ConsensusError


@dataclass
class ComposeResult:
    """What :func:`compose` wrote."""

    manifest: Path
    experts: list  # ExpertFile, in manifest order
    weights: list[float] | None = None  # manual weights as written (summing to one)
    weights_normalized: bool = False  # the given weights were rescaled to sum to one
    router_path: Path | None = None
    router_variant: str | None = None
    router_result: object = None  # TrainResult when the router was learned here
    notes: list[str] = field(default_factory=list)  # compatibility notes for the user

    def describe(self) -> str:
        if self.weights is not None:
            return ", ".join(f"{f.modality} {v:.3g}" for f, v in zip(self.experts, self.weights))
        if self.router_result is not None:
            r = self.router_result
            w = r.history[-1].get("weights") if r.history else None
            spread = r.extra.get("weight_spread") or []
            return (f"learned {self.router_variant} router {self.router_path} (val loss {r.val_loss:.4f}; mean "
                    f"weights {w}; spread over observations {spread})")
        return f"router {self.router_path} ({self.router_variant})"


def compose(experts: Sequence[str | os.PathLike], out: str | os.PathLike, *,
            weights: Sequence[float] | str | None = None, router: str | os.PathLike | None = None,
            data: str | os.PathLike | None = None, variant: str = "modality", sampler=None,
            n_action_steps: int = 8, action_stats: str | os.PathLike | None = None,
            prior: str | os.PathLike | None = None, prior_strength: float = 1.0, gate=None, train_cfg=None,
            camera_dropout: float = 0.0, tactile_noise: float = 0.0, router_windows: str = "router", console=None,
            show_progress: bool = False, name: Callable[[str], str] = str) -> ComposeResult:
    """Write the manifest ``out`` composing ``experts`` (expert files).

    Give exactly one of ``weights`` (one per expert, or ``"equal"`` / ``"0.5,0.5"``) and ``router``:
    ``"learned"`` fits a router on ``data`` (``train_cfg``; written beside the manifest as
    ``<out>.router.st``), any other value is a router file to bind. ``sampler`` is a
    :class:`~consensus_cli.diffusion.SamplerConfig` (default DDIM, 16 steps); ``action_stats`` a dataset or
    expert whose action normalization all experts share; ``prior``/``gate``: the extensions of
    docs/extensions.md. ``router_windows``: "router" fits a learned router on the demos the dataset holds out
    from the experts (collect --router-fraction) where it has them, "all" on every training demo. ``name``
    spells an option in errors as the caller does (the CLI: its flag).
    """
    from consensus_cli.diffusion import SamplerConfig
    from consensus_cli.policy.composed import check_prior
    from consensus_cli.policy.expert_file import load_expert
    from consensus_cli.policy.manifest import (check_compatible, check_compose_options, check_n_action_steps,
                                               normalize_weights, parse_weights, write_manifest)

    out = Path(out)
    if (weights is None) == (router is None):
        raise ConsensusError("give exactly one of weights (e.g. 0.5,0.5 or equal) and a router (learned or a file)")
    learned = isinstance(router, str) and router == "learned"
    if not learned:
        for key, value in (("camera_dropout", camera_dropout), ("tactile_noise", tactile_noise)):
            if value:
                raise ConsensusError(f"{name(key)} is a router-training option: use it with {name('router')} learned")
    if learned and data is None:
        raise ConsensusError("a learned router needs the demonstrations to fit on (data)")
    sampler = sampler or SamplerConfig("ddim", 16)
    check_compose_options(len(experts), sampler, name)
    stats = None
    if action_stats is not None:
        from consensus_cli.training.train_expert import read_action_stats

        s = read_action_stats(action_stats)
        stats = {"source": Path(action_stats).name, "min": s["min"].tolist(), "max": s["max"].tolist()}
    files = [load_expert(p) for p in experts]
    check_n_action_steps(n_action_steps, files, name)  # the range the experts allow, before any router training
    prior_file = None if prior is None else load_expert(prior)
    check_prior(prior_file, prior_strength)
    notes = check_compatible(files + ([prior_file] if prior_file else []), stats, name)
    if prior_file is not None and len(files) < 2:
        notes.append("with one expert the prior has no effect (c = strength x (N - 1) = 0)")
    kw = dict(sampler=sampler, n_action_steps=n_action_steps, action_stats=stats, prior=prior_file,
              prior_strength=prior_strength, gate=gate)
    if weights is not None:
        values = parse_weights(weights, len(files), name) if isinstance(weights, str) else [float(v) for v in weights]
        values, changed = normalize_weights(values, len(files))
        write_manifest(out, files, weights=values, **kw)
        return ComposeResult(out, files, weights=values, weights_normalized=changed, notes=notes)
    if learned:
        from consensus_cli.training.train_composed import train_router

        router_path = out.with_suffix(".router.st")
        files, _, result = train_router(list(experts), data, router_path, variant=variant, train_cfg=train_cfg,
                                        console=console, show_progress=show_progress, camera_dropout=camera_dropout,
                                        tactile_noise=tactile_noise, prior=prior_file,
                                        prior_strength=prior_strength, gate=gate, windows=router_windows)
        write_manifest(out, files, router_path=router_path, router_variant=variant, **kw)
        return ComposeResult(out, files, router_path=router_path, router_variant=variant, router_result=result,
                           notes=notes)
    from consensus_cli.policy.router import load_router

    router_path = Path(router)
    _, meta = load_router(router_path, files)
    write_manifest(out, files, router_path=router_path, router_variant=meta.get("variant"), **kw)
    return ComposeResult(out, files, router_path=router_path, router_variant=meta.get("variant"), notes=notes)
