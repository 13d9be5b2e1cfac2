"""`train-expert`: one modality expert, each sub-policy on its own noise-prediction loss."""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from rich.console import Console

from consensus_cli.data.augment import Augmentation
from consensus_cli.data.dataset import DemoDataset
from consensus_cli.data.keys import ROBOT_STATE_KEY
from consensus_cli.data.sampler import WindowSampler
from consensus_cli.diffusion import NoiseSchedule
from consensus_cli.errors import ConsensusError
from consensus_cli.networks.encoders import drawing_rows
from consensus_cli.policy.checkpoint import EXPERT_KIND, file_kind, load_tensors
from consensus_cli.policy.config import ExpertConfig
from consensus_cli.policy.expert import ModalityExpert
from consensus_cli.policy.expert_file import save_expert
from consensus_cli.policy.modalities import get_modality
from consensus_cli.training.curves import log_paths
from consensus_cli.training.distributed import is_main_process
from consensus_cli.training.trainer import (TrainConfig, Trainer, TrainResult, check_finite, seeded_init,
                                            training_draws)


def split_modality_spec(spec: str) -> tuple[str, list[str] | None]:
    """'features:features_a' -> ('features', ['features_a']): a modality restricted to some of its keys."""
    if ":" not in spec:
        return spec, None
    modality, keys = spec.split(":", 1)
    return modality, [k for k in keys.split(";") if k]


def select_obs_keys(modality: str, available: Sequence[str], data_name: str, obs_keys: Sequence[str] | None = None) -> list[str]:
    """The dataset keys a (possibly '+'-joined) modality reads, or a user's explicit subset of them."""
    modality, from_spec = split_modality_spec(modality)
    obs_keys = obs_keys or from_spec
    keys: list[str] = []
    for m in modality.split("+"):
        mod = get_modality(m)
        found = mod.select_keys(available)
        if not found and not mod.keyless:
            raise ConsensusError(f"dataset '{data_name}' has no '{m}' observation (it has {sorted(available)}); "
                                 f"pick a modality the data carries")
        keys += found
    if obs_keys:
        bad = [k for k in obs_keys if k not in keys]
        if bad:
            raise ConsensusError(f"obs keys {bad} are not '{modality}' keys of the dataset (those are {keys})")
        keys = [k for k in keys if k in obs_keys]
    if ROBOT_STATE_KEY not in available:
        raise ConsensusError(f"dataset '{data_name}' has no '{ROBOT_STATE_KEY}' observation, which every expert reads")
    return keys


def read_action_stats(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Action normalization stats from a dataset (.h5) or an expert file (.st)."""
    path = Path(path)
    if file_kind(path) == EXPERT_KIND:
        tensors, _ = load_tensors(path, EXPERT_KIND, "expert file")
        return {k: tensors[f"normalizers.actions.{k}"].numpy() for k in ("min", "max", "mean", "std")}
    with DemoDataset(path) as ds:
        return ds.stats["actions"]


@dataclass
class DataSplits:
    train: WindowSampler
    valid: WindowSampler | None
    obs_shapes: dict
    stats: dict
    provenance: dict


def load_splits(data: str | os.PathLike, keys: Sequence[str], cfg: ExpertConfig, windows: str = "experts") -> DataSplits:
    """The training and validation windows of ``keys``. ``windows``: which training demos (DemoDataset.
    training_demos): "experts" leaves out the demos a dataset holds out for routers, "router" takes only those
    (all training demos when the dataset holds none out), "all" every training demo."""
    with DemoDataset(data) as ds:
        read = list(keys) + [ROBOT_STATE_KEY]
        for k in read:
            if k not in ds.obs_shapes:
                raise ConsensusError(f"dataset '{data}' has no observation '{k}'")
        if ds.action_dim != cfg.action_dim:
            cfg.action_dim = ds.action_dim
        train_names = ds.training_demos(windows)
        train_eps = [ds.read_episode(n, read) for n in train_names]
        valid_names = ds.split("valid")
        valid_eps = [ds.read_episode(n, read) for n in valid_names]
        mk = lambda eps: WindowSampler(eps, read, cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps)
        prov = {"dataset": Path(data).name, "dataset_sha256": ds.sha256(), "task": ds.task, "env_args": ds.env_args,
                "n_demos": len(ds.demo_names), "collection_seeds": ds.collection_seeds}
        if ds.has_router_split:  # recorded only where it applies, so files trained without it read as before
            prov["training_demos"] = {"windows": windows, "n": len(train_names)}
        return DataSplits(train=mk(train_eps), valid=mk(valid_eps) if valid_eps else None,
                          obs_shapes=dict(ds.obs_shapes), stats=dict(ds.stats), provenance=prov)


def training_provenance(splits: DataSplits, tcfg: TrainConfig, result: TrainResult, **extra) -> dict:
    """What a trained file records about its run: the data, the schedule of the run and its final losses."""
    return {**splits.provenance, "steps": result.steps, "batch_size": tcfg.batch_size, "seed": tcfg.seed,
            "lr": tcfg.lr, "train_loss": round(result.train_loss, 6),
            "val_loss": None if result.val_loss is None else round(result.val_loss, 6), **extra}


# Training options recorded in a file's provenance only when set, so files trained without them read as before.
OPTION_DEFAULTS = {"noise_draws": 1, "gate_silent": False, "gate_threshold": 0.0, "gate_closed_width": 0.0,
                   "gate_dead_camera": False, "camera_dropout": 0.0, "tactile_noise": 0.0}


def options_set(**options) -> dict:
    """The options (of OPTION_DEFAULTS) that differ from their defaults, for a provenance record."""
    return {k: v for k, v in options.items() if v != OPTION_DEFAULTS[k]}


def expert_loss(model: ModalityExpert, batch: dict, gen, draws: int = 1, aug: Augmentation = Augmentation(),
                cameras: Sequence[str] = (), pads: Sequence[str] = ()):
    obs, shard = batch["obs"], batch.get("shard")
    if model.training:
        obs = aug.apply(obs, cameras, pads, rows=None if shard is None else shard.window_rows)
    if shard is None:
        total, per = model.loss(obs, batch["action"], gen, draws=draws)
    else:
        total, per = sharded_expert_loss(model, obs, batch["action"], gen, draws, shard)
    return total, {"subpolicy_losses": [round(float(x), 5) for x in per]}


def sharded_expert_loss(model: ModalityExpert, obs: dict, actions: torch.Tensor, gen, draws: int, shard):
    """ModalityExpert.loss on this rank's rows of a global batch: the noise and steps are those one process
    draws for the whole batch (trainer.training_draws), so that the ranks together train as one process."""
    noise, k, a_k = training_draws(model.schedule, model.normalize_actions(actions), gen, draws, shard)
    with drawing_rows(model, shard.window_rows):  # random crops drawn for the global batch, as one process does
        conds = model.conditions(model.normalize_obs(obs))
    per = torch.stack([F.mse_loss(sp(a_k, k, c.repeat(draws, 1)), noise) for sp, c in zip(model.subpolicies, conds)])
    return per.sum(), per.detach()


@dataclass(frozen=True)
class ExpertOptions:
    """The options of an expert training that shape its network and its training windows, checked in one place
    for the command line, recipes and direct callers. ``check(name)`` spells each field as the caller does
    (the CLI: its flag; a recipe: ``train[1].size``)."""

    modality: str  # rgb, tactile, ..., rgb+tactile with a fusion, or rgb:rgb_left (some of its keys)
    K: int = 2
    size: str = "small"
    views: str = "modality"
    fusion: str = "none"
    state_fields: tuple[str, ...] = ()
    camera_dropout: float = 0.0
    tactile_noise: float = 0.0

    def check(self, name: Callable[[str], str] = str) -> "ExpertOptions":
        from consensus_cli.policy.config import FUSIONS, NETWORK_SIZES, VIEWS

        def need(ok: bool, key: str, msg: str) -> None:
            if not ok:
                raise ConsensusError(f"{name(key)} {msg}")

        mods = split_modality_spec(self.modality)[0].split("+")
        for m in mods:
            try:
                get_modality(m)
            except ConsensusError as e:
                raise ConsensusError(f"{name('modality')}: {e}") from None
        need(self.size in NETWORK_SIZES, "size", f"must be one of {', '.join(NETWORK_SIZES)}, got {self.size!r}")
        need(self.fusion in FUSIONS, "fusion", f"must be one of {', '.join(FUSIONS)}, got {self.fusion!r}")
        need(self.views in VIEWS, "views", f"must be one of {', '.join(VIEWS)}, got {self.views!r}")
        need(self.K >= 1, "K", f"must be >= 1 (sub-policies), got {self.K}")
        need((len(mods) > 1) == (self.fusion != "none"), "fusion", "must be concat or moe exactly when the modality "
             f"joins several with '+' (modality {self.modality!r}, fusion {self.fusion!r})")
        try:
            ExpertConfig(state_fields=tuple(self.state_fields))  # the expert's own check of the field names
        except ConsensusError as e:
            raise ConsensusError(f"{name('state_fields')}: {e}") from None
        Augmentation.from_options(self.camera_dropout, self.tactile_noise, name=name)
        need(not self.camera_dropout or "rgb" in mods, "camera_dropout", f"drops cameras, but modality {self.modality!r} reads none")
        need(not self.tactile_noise or "tactile" in mods, "tactile_noise",
             f"adds noise to tactile pads, but modality {self.modality!r} reads none")
        return self


def expert_config(modality: str, keys: Sequence[str], size: str = "small", num_subpolicies: int = 2,
                  views: str = "modality", fusion: str = "none", state_fields: Sequence[str] | None = None) -> ExpertConfig:
    """The network train_expert builds for these options (a fusion baseline is one policy unless K is given)."""
    k = 1 if fusion != "none" and num_subpolicies == 2 else num_subpolicies
    return ExpertConfig.with_size(size, modality=modality, obs_keys=list(keys), num_subpolicies=k, views=views,
                                  fusion=fusion, state_fields=tuple(state_fields or ()))


def expert_parameters(data: str | os.PathLike, modality: str, size: str = "small", num_subpolicies: int = 2,
                      views: str = "modality", fusion: str = "none", state_fields: Sequence[str] | None = None) -> int:
    """Parameters of the expert train_expert would train on ``data`` with these options (nothing is trained)."""
    with DemoDataset(data) as ds:
        keys = select_obs_keys(modality, ds.obs_keys, str(data))
        shapes, stats = dict(ds.obs_shapes), dict(ds.stats)
    cfg = expert_config(modality, keys, size, num_subpolicies, views, fusion, state_fields)
    return count_expert_parameters(cfg, shapes, stats)


MATCH_TOLERANCE = 0.10  # a matched baseline's parameters within 10% of its target


def scale_widths(cfg: ExpertConfig, factor: float) -> ExpertConfig:
    """``cfg`` with every width (U-Net levels, image and tactile trunks, point and feature MLPs) times ``factor``,
    rounded to a multiple of the GroupNorm groups (at least one group's worth)."""
    import dataclasses

    g = max(1, cfg.n_groups)

    def scaled(widths):
        return tuple(max(g, int(round(w * factor / g)) * g) if w else w for w in widths)

    return dataclasses.replace(cfg, down_dims=scaled(cfg.down_dims), image_widths=scaled(cfg.image_widths),
                               tactile_widths=scaled(cfg.tactile_widths), point_hidden=scaled(cfg.point_hidden),
                               feature_hidden=scaled(cfg.feature_hidden))


def count_expert_parameters(cfg: ExpertConfig, obs_shapes: dict, stats: dict) -> int:
    with torch.device("meta"):  # shapes only: no memory, no initialisation
        expert = ModalityExpert(cfg, obs_shapes, stats, NoiseSchedule())
    return int(sum(p.numel() for p in expert.parameters()))


def match_parameters(cfg: ExpertConfig, obs_shapes: dict, stats: dict, target: int) -> ExpertConfig:
    """The width-scaled ``cfg`` whose expert has the parameter count closest to ``target`` (a bisection on the
    width factor; parameters grow about as its square), refused in one line when none is within 10%."""
    if target < 1:
        raise ConsensusError(f"match params: the target must be >= 1 parameters, got {target}")
    count = lambda f: count_expert_parameters(scale_widths(cfg, f), obs_shapes, stats)
    lo, hi = 1 / 64, 64.0
    best = (abs(count(1.0) - target), 1.0)
    for _ in range(40):
        mid = (lo * hi) ** 0.5
        n = count(mid)
        best = min(best, (abs(n - target), mid))
        if n == target:
            break
        lo, hi = (mid, hi) if n < target else (lo, mid)
        if hi / lo < 1.0005:
            break
    factor = best[1]
    n = count(factor)
    if abs(n - target) > MATCH_TOLERANCE * target:
        raise ConsensusError(f"match params: no width scaling of this {cfg.modality} network comes within "
                             f"{MATCH_TOLERANCE:.0%} of {target:,} parameters (closest {n:,}); choose another size")
    return scale_widths(cfg, factor)


def file_parameters(paths: Sequence[str | os.PathLike]) -> int:
    """Parameters of the experts in these files (a composition's experts; its router adds well under 1%)."""
    from consensus_cli.networks import count_parameters
    from consensus_cli.policy.expert_file import load_expert

    return int(sum(count_parameters(load_expert(p).expert) for p in paths))


def train_expert(data: str | os.PathLike, modality: str, out: str | os.PathLike, *, cfg: ExpertConfig | None = None,
                 size: str = "small", num_subpolicies: int = 2, views: str = "modality", fusion: str = "none",
                 obs_keys: Sequence[str] | None = None, state_fields: Sequence[str] | None = None,
                 train_cfg: TrainConfig | None = None, camera_dropout: float = 0.0, tactile_noise: float = 0.0,
                 action_stats: str | os.PathLike | None = None, resume: bool = False,
                 schedule: NoiseSchedule | None = None, console: Console | None = None,
                 show_progress: bool = True, parameters: int | None = None) -> tuple[ModalityExpert, TrainResult]:
    """Train one expert on `data` and write it to `out` (atomically). Returns the EMA expert.

    ``parameters``: scale the network's widths (U-Net and encoders alike) so that the expert has this many
    parameters, within 10% (:func:`match_parameters`): a baseline with the parameter count of the composition it
    is compared with (e.g. :func:`file_parameters` of its expert files).

    ``camera_dropout``: the probability that a training window loses one of its cameras; ``tactile_noise``: the
    highest level of the Gaussian noise added to the tactile pads of a training window (both data/augment.py).
    """
    train_cfg = train_cfg or TrainConfig()
    train_cfg.check()  # the device first: a missing GPU is one line before any data is read
    ExpertOptions(modality, num_subpolicies, size, views, fusion, tuple(state_fields or ()), camera_dropout,
                  tactile_noise).check()
    with DemoDataset(data) as ds:
        keys = select_obs_keys(modality, ds.obs_keys, str(data), obs_keys)
    aug = Augmentation.from_options(camera_dropout, tactile_noise)
    cameras, pads = aug.keys(keys)
    if cfg is None:
        cfg = expert_config(modality, keys, size, num_subpolicies, views, fusion, state_fields)
    else:
        cfg.obs_keys = keys
    # demos a dataset holds out are the routers' (mask/train_router); a fusion baseline has no router, so it trains
    # on every training demo: the composition (experts + router) and the baseline see the same demonstrations
    splits = load_splits(data, keys, cfg, windows="all" if cfg.fusion != "none" else "experts")
    stats = splits.stats
    if action_stats is not None:
        stats = {**stats, "actions": read_action_stats(action_stats)}
        splits.provenance["action_stats_from"] = Path(action_stats).name
    if parameters is not None:
        cfg = match_parameters(cfg, splits.obs_shapes, stats, int(parameters))
        splits.provenance["matched_parameters"] = int(parameters)
    expert = seeded_init(train_cfg.seed, lambda: ModalityExpert(cfg, splits.obs_shapes, stats, schedule or NoiseSchedule()))
    loss_fn = functools.partial(expert_loss, draws=train_cfg.noise_draws, aug=aug, cameras=cameras, pads=pads)
    trainer = Trainer(expert, loss_fn, splits.train, splits.valid, train_cfg, label=f"expert {modality}",
                      console=console, show_progress=show_progress)
    state_path = Path(str(out) + ".state")
    log_dir, curve = log_paths(out)  # <out>.tb/ and <out>.loss.png
    ema_expert, result = trainer.fit(state_path=state_path, resume=resume, log_dir=log_dir, curve_path=curve)
    extra = options_set(noise_draws=train_cfg.noise_draws, **aug.options())
    provenance = training_provenance(splits, train_cfg, result, **extra,
                                     epochs=round(result.steps * train_cfg.batch_size / max(1, len(splits.train)), 2))
    if is_main_process():  # under torchrun, rank 0 alone writes
        check_finite(ema_expert, f"the {modality} expert", out)
        save_expert(out, ema_expert, provenance)
    return ema_expert, result
