"""Experiment recipes: one TOML file names the task, the demonstrations, the experts and baselines to
train, how to compose them into named policies, how to evaluate them, and the claims to check.

The format, section by section, is in docs/recipes.md. Each section becomes a typed spec here, checked
when the file is read: an unknown key, a missing section or an impossible value raises a ConsensusError
that names the field (e.g. ``train[1].steps``). ``replicates = N`` adds the replicas ``<name>-r1`` ... of
every [[train]] and [[policy]] entry (seed + 1, ...)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
try:
    import tomllib  # novermin (tomli below on 3.10)
except ModuleNotFoundError:  # Python 3.10: the same parser, packaged as tomli
    import tomli as tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from consensus_cli.errors import ConsensusError
from consensus_cli.evaluation.importance import ImportanceConfig
from consensus_cli.schema import Anything, Float, Int, List, Map, Spec, Str, build_dataclass, spec_of_type, validate

POLICY_KINDS = ("expert", "manual", "router", "joint")
APPLIES_TO = {  # [[policy]] options that only some kinds take
    "prior": ("manual", "router"), "gate_silent": ("manual", "router", "joint"), "camera_dropout": ("router", "joint"),
    "tactile_noise": ("router", "joint"), "init": ("joint",), "noise_draws": ("joint",), "state_fields": ("joint",)}
ROUTER_VARIANTS = ("modality", "subpolicy", "timestep")


# --- the typed sections -------------------------------------------------------------------------
@dataclass
class CollectSpec:
    episodes: int  # successful scripted demonstrations to keep
    seed: int = 0  # seeds seed, seed+1, ... are tried (at most 2*episodes+10 of them)
    workers: int = 1
    valid_fraction: float = 0.1
    router_fraction: float = 0.0  # training demos held out from the experts for the learned routers (mask/train_router)
    env: dict = field(default_factory=dict)  # env config overrides
    perturb: list[str] = field(default_factory=list)  # recovery demonstrations (extension): rollout specs
    perturb_fraction: float = 0.25  # the fraction of seeds run under `perturb`

    def seed_range(self) -> range:
        """Every seed the collector may try (its worst case), so evaluation can stay clear of them."""
        return range(self.seed, self.seed + 2 * self.episodes + 10)


@dataclass
class TrainSpec:
    name: str  # file stem: experts/<name>.st
    modality: str  # rgb, tactile, ... or rgb+tactile for the fusion baselines
    steps: int
    K: int = 2  # sub-policies (the fusion baselines use one policy)
    size: str = "small"
    batch_size: int = 32
    lr: float = 3e-4
    fusion: str = "none"  # none | concat | moe
    views: str = "modality"
    seed: int = 0
    state_fields: list[str] = field(default_factory=list)  # robot-state fields read (empty: all)
    noise_draws: int = 1  # (noise, k) draws per window in each step
    camera_dropout: float = 0.0  # probability that a training window loses one camera (rgb modalities)
    tactile_noise: float = 0.0  # highest level of the Gaussian noise on a training window's tactile pads (extension)
    match_params: list[str] = field(default_factory=list)  # [[train]] names: widths scaled to their parameters' sum

    def options(self):
        """The library's options of this training (network and augmentation), which check themselves."""
        from consensus_cli.training.train_expert import ExpertOptions

        return ExpertOptions(self.modality, self.K, self.size, self.views, self.fusion, tuple(self.state_fields),
                             self.camera_dropout, self.tactile_noise)


@dataclass
class PolicySpec:
    name: str
    kind: str  # expert | manual | router | joint
    expert: str = ""  # kind expert: the train entry to run alone
    experts: list[str] = field(default_factory=list)  # kinds manual, router: train entries to compose
    weights: list[float] = field(default_factory=list)  # kind manual
    prior: str = ""  # kinds manual, router: a [[train]] entry with modality "state", divided out of the product
    prior_strength: float = 1.0
    gate_silent: bool = False  # kinds manual, router, joint: leave silent experts out of a chunk (extension)
    gate_threshold: float = 0.0  # with gate_silent: silent = no own input above this magnitude (0: exactly zero)
    gate_closed_width: float = 0.0  # with gate_silent: tactile stays in while the gripper is closed below this (m)
    gate_dead_camera: bool = False  # with gate_silent: a camera expert sits out while any one of its cameras is black
    camera_dropout: float = 0.0  # kinds router, joint: training windows lose one camera at this rate (extension)
    tactile_noise: float = 0.0  # kinds router, joint: noise up to this level on training windows' pads (extension)
    variant: str = "modality"  # router variant (router, joint)
    steps: int = 0  # router / joint training steps
    batch_size: int = 32
    lr: float = 1e-3
    seed: int = 0
    modalities: list[str] = field(default_factory=list)  # kind joint
    init: list[str] = field(default_factory=list)  # kind joint: [[train]] entries to start from, one per modality
    router: str = "learned"  # kind joint: learned | equal
    expert_loss_weight: float = 1.0
    size: str = "small"
    K: int = 2
    noise_draws: int = 1  # kind joint: (noise, k) draws per window in each step
    state_fields: list[str] = field(default_factory=list)  # kind joint from scratch: robot-state fields read (empty: all)

    def augmentation(self, name: Callable[[str], str] = str):
        """A router's or joint training's window augmentations, built and checked by the library's validator."""
        from consensus_cli.data.augment import Augmentation

        return Augmentation.from_options(self.camera_dropout, self.tactile_noise, name=name)

    def silence_gate(self, name: Callable[[str], str] = str):
        """The policy's silence gate (None without gate_silent), built and checked by the gate itself."""
        from consensus_cli.policy.gate import SilenceGate

        return SilenceGate.from_options(self.gate_silent, self.gate_threshold, self.gate_closed_width,
                                        self.gate_dead_camera, name=name)


_DEFAULTS = {f.name: f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
             for f in dataclasses.fields(PolicySpec)}


@dataclass
class EvalSpec:
    episodes: int
    seed: int  # first evaluation seed; must not overlap the collection seeds
    workers: int = 1
    sampler: str = "ddim"
    sampler_steps: int = 16
    eta: float = 0.0  # ddim stochasticity (0 deterministic, 1 ancestral); see diffusion/samplers.py
    n_action_steps: int = 8
    policies: list[str] = field(default_factory=list)  # empty: every policy
    env: dict = field(default_factory=dict)  # env config overrides at evaluation (e.g. time_limit_s)


@dataclass
class RobustnessSpec:
    policies: list[str] = field(default_factory=list)  # empty: every evaluated policy
    episodes: int = 0  # 0: as many as [evaluate]
    seed: int = -1  # -1: the [evaluate] seed (so deltas compare the same configurations)
    conditions: dict = field(default_factory=dict)  # name -> list of perturbation specs


@dataclass
class ImportanceSpec(ImportanceConfig):
    """[importance]: the policy to analyse plus the fields of ImportanceConfig (noise_sigma, episodes, ...)."""

    policy: str = ""


TARGET_KINDS = ("success", "importance", "weight", "wall-time")


@dataclass
class TargetSpec:
    claim: str  # the paper's claim in words, e.g. "learned router above concatenation by >= 15 points"
    kind: str  # success | importance | weight | wall-time
    value: str = ""  # success: policy[@condition]; importance, weight: modality@pre|post; wall-time: none
    at_least: float | None = None  # success, importance: the bound
    over: str = ""  # the reference it is compared with (difference for success, ratio for importance)
    at_most: float | None = None  # wall-time: the bound, in minutes


@dataclass
class Recipe:
    name: str
    task: str
    collect: CollectSpec
    train: list[TrainSpec]
    policies: list[PolicySpec]
    evaluate: EvalSpec
    robustness: RobustnessSpec | None = None
    importance: ImportanceSpec | None = None
    targets: list[TargetSpec] = field(default_factory=list)
    description: str = ""
    workers: int = 1  # parallel processes for independent trainings
    replicates: int = 1  # training seeds: entries named <name>-r1 ... repeat each training and evaluation
    device: str = "auto"  # where networks train and evaluate: auto, cpu, cuda, cuda:N, mps
    path: str = ""
    raw: dict = field(default_factory=dict, repr=False)

    def trained(self, name: str) -> TrainSpec:
        return next(t for t in self.train if t.name == name)

    def policy(self, name: str) -> PolicySpec:
        return next(p for p in self.policies if p.name == name)

    def training_windows(self, name: str) -> int:
        """The training windows (steps x batch size) behind policy ``name``: its experts' trainings (and a
        prior's), plus its router's or its joint training's. Noise draws per window are not counted."""
        p = self.policy(name)
        own = lambda t: t.steps * t.batch_size  # noqa: E731
        experts = [p.expert] if p.kind == "expert" else list(p.init if p.kind == "joint" else p.experts)
        n = sum(own(self.trained(e)) for e in experts) + (own(self.trained(p.prior)) if p.prior else 0)
        return n + (own(p) if p.kind in ("router", "joint") else 0)

    def eval_policies(self) -> list[str]:
        return list(self.evaluate.policies) or [p.name for p in self.policies]

    def robust_policies(self) -> list[str]:
        if self.robustness is None or not self.robustness.conditions:
            return []
        return list(self.robustness.policies) or self.eval_policies()

    def replicas(self, name: str) -> list[str]:
        """A [[train]] or [[policy]] name and its replicas' names, in replicate order (just the name when
        the recipe has one replicate)."""
        return [name] + [replica_name(name, r) for r in range(1, self.replicates)]

    def originals(self, names: list[str]) -> list[str]:
        """The names in ``names`` that are not replicas, in order."""
        replicas = {replica_name(n, r) for n in names for r in range(1, self.replicates)}
        return [n for n in names if n not in replicas]


def replica_name(name: str, r: int) -> str:
    """The name of replicate ``r`` (0: the entry itself) of a [[train]] or [[policy]] entry."""
    return name if r == 0 else f"{name}-r{r}"


def _replicate(recipe: "Recipe") -> None:
    """Add the replicas of every training and policy (in replicate order, so the first replicate's steps run
    first), their evaluations and their robustness runs."""
    n = recipe.replicates
    if n == 1:
        return

    def rn(names: list[str], r: int) -> list[str]:
        return [replica_name(x, r) for x in names]

    base_train, base_policies = list(recipe.train), list(recipe.policies)
    for r in range(1, n):
        recipe.train += [dataclasses.replace(t, name=replica_name(t.name, r), seed=t.seed + r) for t in base_train]
        recipe.policies += [dataclasses.replace(
            p, name=replica_name(p.name, r), expert=replica_name(p.expert, r) if p.expert else "",
            experts=rn(p.experts, r), prior=replica_name(p.prior, r) if p.prior else "", init=rn(p.init, r),
            seed=p.seed + r) for p in base_policies]
    if recipe.evaluate.policies:
        recipe.evaluate.policies = [replica_name(x, r) for r in range(n) for x in recipe.evaluate.policies]
    if recipe.robustness is not None and recipe.robustness.policies:
        recipe.robustness.policies = [replica_name(x, r) for r in range(n) for x in recipe.robustness.policies]


def section_hash(obj: Any) -> str:
    """A stable hash of a recipe section (dataclass, dict or list)."""
    if dataclasses.is_dataclass(obj):
        obj = dataclasses.asdict(obj)
    text = json.dumps(obj, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


# --- generic typed parsing: the schema checker (consensus_cli/schema.py) on the dataclasses' fields ---------
MAX_EPISODES = 100_000  # collect, evaluate, robustness, importance episodes
MAX_STEPS = 10_000_000  # optimizer steps of a training
MAX_SEED = 2 ** 31 - 1
MAX_WORKERS = 256
MAX_REPLICATES = 100
MAX_BATCH = 65_536
MAX_NOISE_DRAWS = 64

_TABLE = "a table"


def _seed(lo: int = 0) -> Int:
    return Int(lo, MAX_SEED)


def _bounds() -> dict[type, dict[str, Spec]]:
    """The bound of every field whose size drives an allocation or a loop (the rest: its type alone)."""
    from consensus_cli.diffusion.samplers import SAMPLERS
    from consensus_cli.policy.checkpoint import MAX_EXPERTS
    from consensus_cli.policy.config import MAX_DIFFUSION_STEPS, MAX_HORIZON, MAX_SUBPOLICIES

    trained = {"steps": Int(1, MAX_STEPS), "batch_size": Int(1, MAX_BATCH), "K": Int(1, MAX_SUBPOLICIES),
               "noise_draws": Int(1, MAX_NOISE_DRAWS), "seed": _seed(), "lr": Float(0.0, lo_open=True)}
    return {
        CollectSpec: {"episodes": Int(1, MAX_EPISODES), "seed": _seed(), "workers": Int(1, MAX_WORKERS),
                      "env": Map(Anything(), desc=_TABLE), "perturb": List(Str(), max_len=64)},
        TrainSpec: dict(trained),
        PolicySpec: {**trained, "steps": Int(0, MAX_STEPS), "experts": List(Str(), max_len=MAX_EXPERTS),
                     "weights": List(Float(), max_len=MAX_EXPERTS), "modalities": List(Str(), max_len=MAX_EXPERTS),
                     "init": List(Str(), max_len=MAX_EXPERTS)},
        EvalSpec: {"episodes": Int(1, MAX_EPISODES), "seed": _seed(), "workers": Int(1, MAX_WORKERS),
                   "sampler": Str(choices=SAMPLERS), "sampler_steps": Int(1, MAX_DIFFUSION_STEPS),
                   "n_action_steps": Int(1, MAX_HORIZON), "env": Map(Anything(), desc=_TABLE)},
        RobustnessSpec: {"episodes": Int(0, MAX_EPISODES), "seed": _seed(-1), "conditions": Map(Anything(), desc=_TABLE)},
        ImportanceSpec: {"episodes": Int(1, MAX_EPISODES), "seed": _seed(), "draws": Int(1, MAX_NOISE_DRAWS),
                         "stride": Int(1, 1_000_000), "max_steps": Int(0, 10_000_000)},
        TargetSpec: {},
    }


def _coerce(value, tp, where: str):
    return validate(value, spec_of_type(tp), root=where)


def _build(cls, table, where: str):
    """Build dataclass `cls` from a TOML table, refusing unknown keys, missing required ones and values out of bounds."""
    return build_dataclass(cls, table, where, _bounds().get(cls, {}), skip=("path", "raw"))


def _check(cond: bool, where: str, msg: str) -> None:
    if not cond:
        raise ConsensusError(f"{where} {msg}")


def _check_name(name: str, seen: set[str], where: str) -> None:
    """An entry's name becomes a file name and a report key: letters, digits, '_' or '-', used once."""
    _check(name.replace("_", "").replace("-", "").isalnum(), where, f"must be letters, digits, '_' or '-', got {name!r}")
    _check(name not in seen, where, f"'{name}' is used twice")
    seen.add(name)


def _check_modality_keys(spec: str, collect: CollectSpec, where: str) -> None:
    """A modality restricted to some keys ('rgb:rgb_left') names keys the collected demonstrations will hold,
    so a misspelt camera is refused when the recipe is read, not when its training starts."""
    from consensus_cli.data.keys import key_kind
    from consensus_cli.sim.env import SimConfig
    from consensus_cli.training.train_expert import split_modality_spec

    modality, keys = split_modality_spec(spec)
    if keys is None:
        return
    _check(bool(keys), where, f"names no keys after ':' in {spec!r}: list them separated by ';', e.g. 'rgb:rgb_left'")
    if "camera" in collect.env:  # other cameras than the default pair: their names are known once collected
        return
    owned = [k for k in SimConfig().observation_keys() if key_kind(k) in modality.split("+")]
    bad = [k for k in keys if k not in owned]
    _check(not bad, where, f"names {', '.join(map(repr, bad))}, not among the {modality} observations the collection "
           f"writes ({', '.join(owned) or 'none'})")


# --- the recipe ---------------------------------------------------------------------------------
def parse_recipe(doc: dict, source: str = "recipe") -> Recipe:
    """Validate a parsed TOML document and return the typed recipe."""
    from consensus_cli.diffusion import SamplerConfig
    from consensus_cli.sim import canonical_task
    from consensus_cli.sim.perturbations import parse_perturbations
    from consensus_cli.training.train_expert import ExpertOptions, split_modality_spec

    top_allowed = {"name", "task", "description", "workers", "replicates", "device", "collect", "train", "policy", "evaluate",
                   "robustness", "importance", "target"}
    unknown = sorted(set(doc) - top_allowed)
    if unknown:
        raise ConsensusError(f"{source}: unknown key '{unknown[0]}' (allowed: {', '.join(sorted(top_allowed))})")
    for sec in ("name", "task", "collect", "train", "policy", "evaluate"):
        if sec not in doc:
            kind = "section" if sec in ("collect", "evaluate") else ("array of tables" if sec in ("train", "policy") else "key")
            raise ConsensusError(f"{source}: missing {kind} '{sec}'" + (f" ([[{sec}]] entries)" if sec in ("train", "policy") else ""))
    name = _coerce(doc["name"], str, "name")
    try:
        task = canonical_task(_coerce(doc["task"], str, "task"))
    except ConsensusError as e:
        raise ConsensusError(f"task: {e}") from None
    workers = validate(doc.get("workers", 1), Int(hi=MAX_WORKERS), root="workers")
    _check(workers >= 1, "workers", f"must be >= 1, got {workers}")
    replicates = validate(doc.get("replicates", 1), Int(hi=MAX_REPLICATES), root="replicates")
    _check(replicates >= 1, "replicates", f"must be >= 1 (the number of training seeds), got {replicates}")
    device = _coerce(doc.get("device", "auto"), str, "device").strip().lower()
    _check(device in ("auto", "cpu", "cuda", "mps") or (device.startswith("cuda:") and device[5:].isdigit()), "device",
           f"must be auto, cpu, cuda, cuda:N or mps, got {doc.get('device')!r}")

    collect = _build(CollectSpec, doc["collect"], "collect")
    _check(0.0 <= collect.valid_fraction < 1.0, "collect.valid_fraction", f"must be in [0, 1), got {collect.valid_fraction}")
    _check(0.0 <= collect.router_fraction < 1.0, "collect.router_fraction",
           f"must be in [0, 1), got {collect.router_fraction}")
    try:
        from consensus_cli.sim.collect import check_collect_perturbations

        check_collect_perturbations(collect.perturb, collect.perturb_fraction, fraction_name="perturb_fraction")
    except ConsensusError as e:
        raise ConsensusError(f"collect.perturb: {e}") from None

    if not isinstance(doc["train"], list) or not doc["train"]:
        raise ConsensusError("train: give at least one [[train]] entry")
    train = [_build(TrainSpec, t, f"train[{i}]") for i, t in enumerate(doc["train"])]
    seen: set[str] = set()
    for i, t in enumerate(train):
        w = f"train[{i}]"
        _check_name(t.name, seen, f"{w}.name")
        t.options().check(name=lambda key, w=w: f"{w}.{key}")  # the library's own check, naming the recipe's fields
        _check_modality_keys(t.modality, collect, f"{w}.modality")
        names = [u.name for u in train]
        for n in t.match_params:
            _check(n in names and n != t.name, f"{w}.match_params",
                   f"names [[train]] entries other than this one, got {n!r} (entries: {', '.join(names)})")

    if not isinstance(doc["policy"], list) or not doc["policy"]:
        raise ConsensusError("policy: give at least one [[policy]] entry")
    policies = [_build(PolicySpec, p, f"policy[{i}]") for i, p in enumerate(doc["policy"])]
    pnames: set[str] = set()
    for i, p in enumerate(policies):
        w = f"policy[{i}]"
        _check_name(p.name, pnames, f"{w}.name")
        _check(p.kind in POLICY_KINDS, f"{w}.kind", f"must be one of {', '.join(POLICY_KINDS)}, got {p.kind!r}")
        if p.kind == "expert":
            _check(p.expert in seen, f"{w}.expert", f"must name a [[train]] entry ({', '.join(sorted(seen))}), got {p.expert!r}")
        if p.kind in ("manual", "router"):
            _check(len(p.experts) >= 1, f"{w}.experts", "must name at least one [[train]] entry")
            for e in p.experts:
                _check(e in seen, f"{w}.experts", f"names {e!r}, which is no [[train]] entry ({', '.join(sorted(seen))})")
                _check(next(t for t in train if t.name == e).fusion == "none", f"{w}.experts",
                       f"names the fusion baseline {e!r}: compose modality experts only")
            _check(len(set(p.experts)) == len(p.experts), f"{w}.experts", "names an expert twice")
        for fld, kinds in APPLIES_TO.items():  # options of some kinds only, set on another
            _check(getattr(p, fld) == _DEFAULTS[fld] or p.kind in kinds, f"{w}.{fld}",
                   f"applies to {' and '.join(', '.join(kinds).rsplit(', ', 1))} policies, not {p.kind!r}")
        _check(not (p.state_fields and p.init), f"{w}.state_fields",
               "applies to joint policies trained from scratch (with init, the fields come from the [[train]] entries)")
        if p.prior:
            _check(p.prior in seen, f"{w}.prior", f"must name a [[train]] entry ({', '.join(sorted(seen))}), got {p.prior!r}")
            _check(next(t for t in train if t.name == p.prior).modality == "state", f"{w}.prior",
                   f"names {p.prior!r}, which is not a state expert (modality = \"state\")")
            _check(0.0 <= p.prior_strength <= 1.0, f"{w}.prior_strength", f"must be in [0, 1], got {p.prior_strength}")
        p.silence_gate(name=lambda key, w=w: f"{w}.{key}")  # the gate's own check, naming the recipe's fields
        p.augmentation(name=lambda key, w=w: f"{w}.{key}")
        expert_specs = p.modalities if p.kind == "joint" else [next((t.modality for t in train if t.name == e), "") for e in p.experts]
        reads = {m for spec in expert_specs for m in split_modality_spec(spec)[0].split("+")}  # the modalities its experts read
        for fld, modality, what in (("gate_dead_camera", "rgb", "gates camera experts"), ("camera_dropout", "rgb", "drops cameras"),
                                    ("tactile_noise", "tactile", "adds noise to tactile pads")):
            _check(not getattr(p, fld) or modality in reads, f"{w}.{fld}",
                   f"{what}, but none of the policy's experts reads {'RGB' if modality == 'rgb' else 'them'}")
        if p.kind == "manual":
            _check(len(p.weights) == len(p.experts), f"{w}.weights",
                   f"needs one weight per expert ({len(p.experts)}), got {len(p.weights)}")
            _check(all(x >= 0 for x in p.weights) and sum(p.weights) > 0, f"{w}.weights",
                   f"must be non-negative and not all zero, got {p.weights}")
        if p.kind in ("router", "joint"):
            _check(p.steps >= 1, f"{w}.steps", f"must be >= 1 for a {p.kind} policy, got {p.steps}")
            _check(p.variant in ROUTER_VARIANTS, f"{w}.variant", f"must be one of {', '.join(ROUTER_VARIANTS)}, got {p.variant!r}")
        if p.kind == "joint":
            _check(len(p.modalities) >= 1, f"{w}.modalities", "must name at least one modality, e.g. [\"rgb\", \"tactile\"]")
            for m in p.modalities:  # each modality's network, as train_expert checks it
                ExpertOptions(m, p.K, p.size, state_fields=tuple(p.state_fields)).check(
                    name=lambda key, w=w: f"{w}.{'modalities' if key == 'modality' else key}")
            _check(p.router in ("learned", "equal"), f"{w}.router", f"must be learned or equal, got {p.router!r}")
            _check(p.expert_loss_weight >= 0, f"{w}.expert_loss_weight", f"must be >= 0, got {p.expert_loss_weight}")
            if p.init:
                _check(len(p.init) == len(p.modalities), f"{w}.init",
                       f"needs one [[train]] entry per modality ({len(p.modalities)}), got {len(p.init)}")
                for e, m in zip(p.init, p.modalities):
                    _check(e in seen, f"{w}.init", f"names {e!r}, which is no [[train]] entry ({', '.join(sorted(seen))})")
                    t = next(t for t in train if t.name == e)
                    _check(t.fusion == "none" and t.modality == m, f"{w}.init",
                           f"names {e!r} (modality {t.modality!r}{', fusion ' + t.fusion if t.fusion != 'none' else ''}) "
                           f"in the place of modality {m!r}: list modality experts in the order of modalities")

    for where, entries in (("train", train), ("policy", policies)):  # a name like another entry's replica's
        owned = {e.name for e in entries}                                # would share its files
        for i, e in enumerate(entries):
            head, sep, tail = e.name.rpartition("-r")
            if sep and tail.isdigit() and head in owned and 1 <= int(tail) < replicates:
                them = f"it {head}-r1" if replicates == 2 else f"them {head}-r1 ... {head}-r{replicates - 1}"
                raise ConsensusError(f"{where}[{i}].name {e.name!r} is the name of replicate {tail} of {head!r} "
                                     f"(replicates = {replicates} names {them}): rename it")

    ev = _build(EvalSpec, doc["evaluate"], "evaluate")
    try:
        SamplerConfig(ev.sampler, ev.sampler_steps, ev.eta)
    except ValueError as e:
        raise ConsensusError(f"evaluate.sampler: {e}") from None
    for pn in ev.policies:
        _check(pn in pnames, "evaluate.policies", f"names {pn!r}, which is no [[policy]] ({', '.join(sorted(pnames))})")
    _no_overlap(range(ev.seed, ev.seed + ev.episodes), collect, "evaluate.seed")

    rob = None
    if "robustness" in doc:
        rob = _build(RobustnessSpec, doc["robustness"], "robustness")
        evaluated = set(ev.policies) or pnames
        for pn in rob.policies:
            _check(pn in evaluated, "robustness.policies", f"names {pn!r}, which is not evaluated ({', '.join(sorted(evaluated))})")
        cnames: set[str] = set()
        for cname, specs in rob.conditions.items():
            w = f"robustness.conditions.{cname}"
            _check_name(cname, cnames, w)
            specs = [specs] if isinstance(specs, str) else specs
            specs = _coerce(specs, list[str], w)
            _check(len(specs) >= 1, w, "needs at least one perturbation spec")
            try:
                parse_perturbations(specs)
            except ConsensusError as e:
                raise ConsensusError(f"{w}: {e}") from None
            rob.conditions[cname] = specs
        if rob.seed < 0:
            rob.seed = ev.seed
        if rob.episodes == 0:
            rob.episodes = ev.episodes
        _no_overlap(range(rob.seed, rob.seed + rob.episodes), collect, "robustness.seed")

    imp = None
    if "importance" in doc:
        imp = _build(ImportanceSpec, doc["importance"], "importance")
        _check(bool(imp.policy), "importance.policy", "is missing: name the [[policy]] to analyse")
        _check(imp.policy in pnames, "importance.policy", f"names {imp.policy!r}, which is no [[policy]] ({', '.join(sorted(pnames))})")
        ImportanceConfig.check(imp, name=lambda key: f"importance.{key}")
        _no_overlap(range(imp.seed, imp.seed + imp.episodes), collect, "importance.seed")

    recipe = Recipe(name=name, task=task, collect=collect, train=train, policies=policies, evaluate=ev,
                    robustness=rob, importance=imp, description=_coerce(doc.get("description", ""), str, "description"),
                    workers=workers, replicates=replicates, device=device, path=source, raw=doc)
    recipe.targets = _parse_targets(doc.get("target", []), recipe)
    _replicate(recipe)
    return recipe


def _parse_targets(raw_targets, recipe: Recipe) -> list[TargetSpec]:
    """[[target]] entries, checked against the policies, conditions and analyses the recipe runs."""
    if not isinstance(raw_targets, list):
        raise ConsensusError("target: write each claim as a [[target]] entry")
    evaluated = recipe.eval_policies()
    robust = recipe.robust_policies()
    conditions = set(recipe.robustness.conditions) if recipe.robustness is not None else set()
    targets = []
    for i, t in enumerate(raw_targets):
        w = f"target[{i}]"
        tg = _build(TargetSpec, t, w)
        _check(tg.kind in TARGET_KINDS, f"{w}.kind", f"must be one of {', '.join(TARGET_KINDS)}, got {tg.kind!r}")
        if tg.kind == "wall-time":
            for fld in ("value", "over", "at_least"):
                _check(getattr(tg, fld) in ("", None), f"{w}.{fld}", "is not used by a wall-time target: give at_most (minutes)")
            _check(tg.at_most is not None and tg.at_most > 0, f"{w}.at_most",
                   "is required for a wall-time target: the bound in minutes, > 0")
            targets.append(tg)
            continue
        _check(tg.at_most is None, f"{w}.at_most", f"is for wall-time targets; a {tg.kind} target takes at_least")
        _check(bool(tg.value), f"{w}.value", "is missing: it is required")
        _check(tg.at_least is not None, f"{w}.at_least", "is missing: it is required")
        _check(math.isfinite(tg.at_least), f"{w}.at_least", f"must be a finite number, got {tg.at_least}")
        for fld in ("value", "over"):
            ref = getattr(tg, fld)
            if not ref and fld == "over":
                continue
            head, _, tail = ref.partition("@")
            if tg.kind == "success":
                _check(head in evaluated, f"{w}.{fld}", f"names {head!r}, which is not evaluated ({', '.join(sorted(evaluated))})")
                _check(not tail or tail in conditions, f"{w}.{fld}",
                       f"names the condition {tail!r}, which is no [robustness.conditions] entry ({', '.join(sorted(conditions)) or 'none'})")
                _check(not tail or head in robust, f"{w}.{fld}",
                       f"names {head!r} under a condition, but [robustness] does not run it")
            else:
                _check(recipe.importance is not None, f"{w}.kind", f"is {tg.kind}, but the recipe has no [importance] section")
                _check(tail in ("pre", "post") and bool(head), f"{w}.{fld}", f"must be modality@pre or modality@post, got {ref!r}")
        _check(tg.kind != "importance" or bool(tg.over), f"{w}.over", "is required for an importance target (the ratio's reference)")
        _check(tg.kind != "weight" or not tg.over, f"{w}.over", "is not used by a weight target: at_least bounds the weight itself")
        targets.append(tg)
    return targets


def _no_overlap(seeds: range, collect: CollectSpec, where: str) -> None:
    tried = collect.seed_range()
    if seeds.start < tried.stop and tried.start < seeds.stop:
        raise ConsensusError(
            f"{where} = {seeds.start} overlaps the seeds collection may try ({tried.start}..{tried.stop - 1}): "
            f"evaluate on unseen configurations, e.g. {where} = {max(1000, tried.stop)}")


def bundled_recipes() -> dict[str, Path]:
    """The recipes installed with the package (consensus_cli/recipes/*.toml), by name."""
    here = Path(__file__).resolve().parent.parent / "recipes"
    return {p.stem: p for p in sorted(here.glob("*.toml"))}


def resolve_recipe(path: str | os.PathLike) -> Path:
    """A recipe file: the path if it exists, else a bundled recipe by name (`quickstart`, `occluded_marker.toml`)."""
    path = Path(path)
    if path.is_file():
        return path
    bundled = bundled_recipes()
    name = path.name[:-len(".toml")] if path.name.endswith(".toml") else path.name
    if len(path.parts) == 1 and name in bundled:
        return bundled[name]
    if path.is_dir():
        raise ConsensusError(f"recipe '{path}' is a directory: give a .toml file or a bundled recipe's name")
    raise ConsensusError(f"recipe '{path}' does not exist: give a .toml file or a bundled recipe's name "
                         f"({', '.join(bundled) or 'none installed'})")


def load_recipe(path: str | os.PathLike) -> Recipe:
    """Read and validate a recipe file, or a recipe installed with the package, by name."""
    path = resolve_recipe(path)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConsensusError(f"recipe '{path}' is not valid TOML: {e}") from None
    try:
        return parse_recipe(doc, str(path))
    except ConsensusError as e:
        raise ConsensusError(f"recipe '{path}': {e}") from None
