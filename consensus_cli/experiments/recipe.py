"""Experiment recipes: one TOML file, its sections read into the typed specs below (the format: docs/recipes.md).

Every field is checked when the file is read: an unknown key, a missing section or an impossible value raises a
ConsensusError that names the field (e.g. ``train[1].steps``). ``replicates = N`` adds the replicas ``<name>-r1``
... of every [[train]] and [[policy]] entry (seed + 1, ...)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
try:
    import tomllib  # novermin (tomli below on 3.10)
except ModuleNotFoundError:  # Python 3.10: the same parser, packaged as tomli
    import tomli as tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from consensus_cli.errors import ConsensusError
from consensus_cli.evaluation.importance import MAX_EPISODES, MAX_SEED, ImportanceConfig
from consensus_cli.schema import Anything, Float, Int, List, Map, Obj, Str, build_dataclass, validate

POLICY_KINDS = ("expert", "manual", "router", "joint")
APPLIES_TO = {  # [[policy]] options that only some kinds take
    "prior": ("manual", "router"), "gate_silent": ("manual", "router", "joint"), "camera_dropout": ("router", "joint"),
    "tactile_noise": ("router", "joint"), "init": ("joint",), "noise_draws": ("joint",), "state_fields": ("joint",),
    "steps": ("router", "joint"), "batch_size": ("router", "joint"), "lr": ("router", "joint")}
TARGET_KINDS = ("success", "importance", "weight", "wall-time")


# --- the typed sections (their keys: docs/recipes.md) ------------------------------------------------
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


@dataclass
class TargetSpec:
    claim: str  # the paper's claim in words, e.g. "learned router above concatenation by >= 15 points"
    kind: str  # success | importance | weight | wall-time
    value: str = ""  # success: policy[@condition]; importance, weight: modality@pre|post; wall-time: none
    at_least: float | None = None  # success, importance, weight: the bound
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
        experts = [p.expert] if p.kind == "expert" else list(p.init if p.kind == "joint" else p.experts)
        trainings = [self.trained(e) for e in experts + ([p.prior] if p.prior else [])]
        trainings += [p] if p.kind in ("router", "joint") else []
        return sum(t.steps * t.batch_size for t in trainings)

    def eval_policies(self) -> list[str]:
        return list(self.evaluate.policies) or [p.name for p in self.policies]

    def robust_policies(self) -> list[str]:
        if self.robustness is None or not self.robustness.conditions:
            return []
        return list(self.robustness.policies) or self.eval_policies()

    def replicas(self, name: str) -> list[str]:
        """A [[train]] or [[policy]] name and its replicas' names, in replicate order."""
        return [replica_name(name, r) for r in range(self.replicates)]

    def originals(self, names: list[str]) -> list[str]:
        """The names in ``names`` that are not replicas, in order."""
        replicas = {replica_name(n, r) for n in names for r in range(1, self.replicates)}
        return [n for n in names if n not in replicas]


def train_config(spec: TrainSpec | PolicySpec, device: str = "cpu"):
    """The library's TrainConfig of a [[train]] entry or a router / joint [[policy]] entry."""
    from consensus_cli.training.trainer import TrainConfig

    return TrainConfig(steps=spec.steps, batch_size=spec.batch_size, lr=spec.lr, seed=spec.seed, device=device,
                       noise_draws=spec.noise_draws)


def replica_name(name: str, r: int) -> str:
    """The name of replicate ``r`` (0: the entry itself) of a [[train]] or [[policy]] entry."""
    return name if r == 0 else f"{name}-r{r}"


def _replicate(recipe: Recipe) -> None:
    """Add the replicas of every training and policy in replicate order (so the first replicate's steps run
    first), and name them in the evaluated and robustness policies."""
    n = recipe.replicates
    rn = lambda names, r: [replica_name(x, r) for x in names]  # noqa: E731
    base_train, base_policies = list(recipe.train), list(recipe.policies)
    for r in range(1, n):
        recipe.train += [dataclasses.replace(t, name=replica_name(t.name, r), seed=t.seed + r) for t in base_train]
        recipe.policies += [dataclasses.replace(
            p, name=replica_name(p.name, r), expert=replica_name(p.expert, r) if p.expert else "",
            experts=rn(p.experts, r), prior=replica_name(p.prior, r) if p.prior else "", init=rn(p.init, r),
            seed=p.seed + r) for p in base_policies]
    for spec in (recipe.evaluate, recipe.robustness):
        if spec is not None and spec.policies:
            spec.policies = [x for r in range(n) for x in rn(spec.policies, r)]


def section_hash(obj: Any) -> str:
    """A stable hash of a recipe section (dataclass, dict or list)."""
    if dataclasses.is_dataclass(obj):
        obj = dataclasses.asdict(obj)
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


# --- checking: the schema checker (consensus_cli/schema.py) on the dataclasses' fields ----------------------
# episodes and seeds: the bounds of an importance analysis (MAX_EPISODES, MAX_SEED), for every section
MAX_WORKERS = 256
MAX_REPLICATES = 100


def _bounds(cls) -> dict:
    """The specs of the fields that a type alone does not check, and that no library config checks (a training's
    numbers are TrainConfig's, an expert's options ExpertOptions'): a choice, a range, or a bound on a size that
    drives an allocation or a loop."""
    from consensus_cli.diffusion.samplers import SAMPLERS
    from consensus_cli.policy.checkpoint import MAX_EXPERTS, ROUTER_VARIANTS
    from consensus_cli.policy.config import MAX_DIFFUSION_STEPS, MAX_HORIZON, MAX_SUBPOLICIES

    table, names = Map(Anything(), desc="a table"), List(Str(), max_len=MAX_EXPERTS)
    seed, episodes, workers = Int(0, MAX_SEED), Int(1, MAX_EPISODES), Int(1, MAX_WORKERS)
    return {
        CollectSpec: {"episodes": episodes, "seed": seed, "workers": workers, "env": table,
                      "valid_fraction": Float(0.0, 1.0, hi_open=True), "router_fraction": Float(0.0, 1.0, hi_open=True),
                      "perturb": List(Str(), max_len=64)},
        TrainSpec: {"K": Int(1, MAX_SUBPOLICIES)},
        PolicySpec: {"K": Int(1, MAX_SUBPOLICIES), "kind": Str(choices=POLICY_KINDS), "experts": names,
                     "weights": List(Float(), max_len=MAX_EXPERTS), "modalities": names, "init": names,
                     "prior_strength": Float(0.0, 1.0), "variant": Str(choices=ROUTER_VARIANTS),
                     "router": Str(choices=("learned", "equal")), "expert_loss_weight": Float(0.0)},
        EvalSpec: {"episodes": episodes, "seed": seed, "workers": workers, "sampler": Str(choices=SAMPLERS),
                   "sampler_steps": Int(1, MAX_DIFFUSION_STEPS), "n_action_steps": Int(1, MAX_HORIZON), "env": table},
        RobustnessSpec: {"episodes": Int(0, MAX_EPISODES), "seed": Int(-1, MAX_SEED), "conditions": table},
        TargetSpec: {"kind": Str(choices=TARGET_KINDS)},
    }.get(cls, {})


def _build(cls, table, where: str):
    """Build dataclass `cls` from a TOML table, refusing unknown keys, missing required ones and values out of bounds."""
    return build_dataclass(cls, table, where, _bounds(cls), skip=("path", "raw"))


def _check(cond: bool, where: str, msg: str) -> None:
    if not cond:
        raise ConsensusError(f"{where} {msg}")


def _check_name(name: str, seen: set[str], where: str) -> None:
    """An entry's name becomes a file name and a report key: letters, digits, '_' or '-', used once."""
    _check(name.replace("_", "").replace("-", "").isalnum(), where, f"must be letters, digits, '_' or '-', got {name!r}")
    _check(name not in seen, where, f"'{name}' is used twice")
    seen.add(name)


def _check_refs(names: list[str], known, where: str, what: str = "[[train]] entry") -> None:
    for n in names:
        _check(n in known, where, f"names {n!r}, which is no {what} ({', '.join(sorted(known))})")


def _check_modality_keys(spec: str, collect: CollectSpec, where: str) -> None:
    """A modality restricted to some keys ('rgb:rgb_left') names keys the collected demonstrations will hold,
    so a misspelt camera is refused when the recipe is read, not when its training starts."""
    from consensus_cli.data.keys import key_kind
    from consensus_cli.sim.env import SimConfig
    from consensus_cli.training.train_expert import split_modality_spec

    modality, keys = split_modality_spec(spec)
    _check(keys != [], where, f"names no keys after ':' in {spec!r}: list them separated by ';', e.g. 'rgb:rgb_left'")
    if keys and "camera" not in collect.env:  # other cameras than the default pair: their names are known once collected
        owned = [k for k in SimConfig().observation_keys() if key_kind(k) in modality.split("+")]
        bad = [k for k in keys if k not in owned]
        _check(not bad, where, f"names {', '.join(map(repr, bad))}, not among the {modality} observations the "
               f"collection writes ({', '.join(owned) or 'none'})")


def _no_overlap(seed: int, episodes: int, collect: CollectSpec, where: str) -> None:
    tried = collect.seed_range()
    if seed < tried.stop and tried.start < seed + episodes:
        raise ConsensusError(
            f"{where} = {seed} overlaps the seeds collection may try ({tried.start}..{tried.stop - 1}): "
            f"evaluate on unseen configurations, e.g. {where} = {max(1000, tried.stop)}")


def _reraise(where: str, check, *args, **kwargs):
    """``check(*args, **kwargs)``, its error prefixed with the recipe field it is about."""
    try:
        return check(*args, **kwargs)
    except (ConsensusError, ValueError) as e:
        raise ConsensusError(f"{where}: {e}") from None


# --- the recipe ---------------------------------------------------------------------------------
def parse_recipe(doc: dict, source: str = "recipe") -> Recipe:
    """Validate a parsed TOML document and return the typed recipe."""
    from consensus_cli.data.augment import Augmentation
    from consensus_cli.diffusion import SamplerConfig
    from consensus_cli.policy.manifest import normalize_weights
    from consensus_cli.sim import canonical_task
    from consensus_cli.sim.collect import check_collect_perturbations
    from consensus_cli.sim.perturbations import parse_perturbations
    from consensus_cli.training.train_expert import ExpertOptions, split_modality_spec

    table, entries = Map(Anything(), desc="a table"), List(Anything(), min_len=1)
    top = validate(doc, Obj({
        "name": Str(), "task": Str(), "description": Str(max_len=4096), "workers": Int(1, MAX_WORKERS),
        "replicates": Int(1, MAX_REPLICATES), "device": Str(), "collect": table, "train": entries, "policy": entries,
        "evaluate": table, "robustness": table, "importance": table, "target": List(Anything())},
        required=("name", "task", "collect", "train", "policy", "evaluate"), desc="a table"),
        fix="a recipe's sections: docs/recipes.md ([[train]], [[policy]] and [[target]] are arrays of tables)")
    name, replicates, device = top["name"], top.get("replicates", 1), top.get("device", "auto").strip().lower()
    task = _reraise("task", canonical_task, top["task"])
    _check(device in ("auto", "cpu", "cuda", "mps") or (device.startswith("cuda:") and device[5:].isdigit()), "device",
           f"must be auto, cpu, cuda, cuda:N or mps, got {doc.get('device')!r}")

    collect = _build(CollectSpec, doc["collect"], "collect")
    _reraise("collect.perturb", check_collect_perturbations, collect.perturb, collect.perturb_fraction,
             name=lambda key: "perturb" if key == "perturbations" else key)

    train = [_build(TrainSpec, t, f"train[{i}]") for i, t in enumerate(doc["train"])]
    names, by_name = [t.name for t in train], {}
    for i, t in enumerate(train):
        w = f"train[{i}]"
        _check_name(t.name, set(by_name), f"{w}.name")
        by_name[t.name] = t
        options = ExpertOptions(t.modality, t.K, t.size, t.views, t.fusion, tuple(t.state_fields), t.camera_dropout,
                                t.tactile_noise)
        options.check(name=lambda key, w=w: f"{w}.{key}")  # the library's own checks, naming the recipe's fields
        train_config(t).check(name=lambda key, w=w: f"{w}.{key}")
        _check_modality_keys(t.modality, collect, f"{w}.modality")
        _check(all(n in names and n != t.name for n in t.match_params), f"{w}.match_params",
               f"names [[train]] entries other than this one, got {t.match_params} (entries: {', '.join(names)})")

    policies = [_build(PolicySpec, p, f"policy[{i}]") for i, p in enumerate(doc["policy"])]
    pnames: set[str] = set()
    for i, p in enumerate(policies):
        w = f"policy[{i}]"
        need = lambda ok, fld, msg, w=w: _check(ok, f"{w}.{fld}", msg)  # noqa: E731
        named = lambda key, w=w: f"{w}.{key}"  # noqa: E731
        _check_name(p.name, pnames, f"{w}.name")
        if p.kind == "expert":
            _check_refs([p.expert], by_name, f"{w}.expert")
        if p.kind in ("manual", "router"):
            need(len(p.experts) >= 1, "experts", "must name at least one [[train]] entry")
            _check_refs(p.experts, by_name, f"{w}.experts")
            for e in p.experts:
                need(by_name[e].fusion == "none", "experts", f"names the fusion baseline {e!r}: compose modality experts only")
            need(len(set(p.experts)) == len(p.experts), "experts", "names an expert twice")
        for fld, kinds in APPLIES_TO.items():  # options of some kinds only, set on another
            need(getattr(p, fld) == _DEFAULTS[fld] or p.kind in kinds, fld,
                 f"applies to {' and '.join(', '.join(kinds).rsplit(', ', 1))} policies, not {p.kind!r}")
        need(not (p.state_fields and p.init), "state_fields",
             "applies to joint policies trained from scratch (with init, the fields come from the [[train]] entries)")
        if p.prior:
            _check_refs([p.prior], by_name, f"{w}.prior")
            need(by_name[p.prior].modality == "state", "prior",
                 f"names {p.prior!r}, which is not a state expert (modality = \"state\")")
        if p.kind in ("router", "joint"):  # the library's own checks, naming the recipe's fields: TrainConfig's, then
            train_config(p).check(name=named)
        p.silence_gate(name=named)  # the gate's and the augmentation's
        Augmentation.from_options(p.camera_dropout, p.tactile_noise, name=named)
        specs = p.modalities if p.kind == "joint" else [by_name[e].modality for e in p.experts if e in by_name]
        reads = {m for spec in specs for m in split_modality_spec(spec)[0].split("+")}  # the modalities its experts read
        for fld, modality, what in (("gate_dead_camera", "rgb", "gates camera experts"),
                                    ("camera_dropout", "rgb", "drops cameras"),
                                    ("tactile_noise", "tactile", "adds noise to tactile pads")):
            need(not getattr(p, fld) or modality in reads, fld,
                 f"{what}, but none of the policy's experts reads {'RGB' if modality == 'rgb' else 'them'}")
        if p.kind == "manual":  # the manifest's own check of manual weights
            _reraise(f"{w}.weights", normalize_weights, p.weights, len(p.experts))
        if p.kind == "joint":
            need(len(p.modalities) >= 1, "modalities", "must name at least one modality, e.g. [\"rgb\", \"tactile\"]")
            for m in p.modalities:  # each modality's network, as train_expert checks it
                ExpertOptions(m, p.K, p.size, state_fields=tuple(p.state_fields)).check(
                    name=lambda key, w=w: f"{w}.{'modalities' if key == 'modality' else key}")
            if p.init:
                need(len(p.init) == len(p.modalities), "init",
                     f"needs one [[train]] entry per modality ({len(p.modalities)}), got {len(p.init)}")
                _check_refs(p.init, by_name, f"{w}.init")
                for e, m in zip(p.init, p.modalities):
                    t = by_name[e]
                    need(t.fusion == "none" and t.modality == m, "init",
                         f"names {e!r} (modality {t.modality!r}{', fusion ' + t.fusion if t.fusion != 'none' else ''}) "
                         f"in the place of modality {m!r}: list modality experts in the order of modalities")

    for where, entries in (("train", train), ("policy", policies)):  # a name like another entry's replica's
        owned = {e.name for e in entries}                                # would share its files
        for i, e in enumerate(entries):
            head, _, tail = e.name.rpartition("-r")
            _check(not (tail.isdigit() and head in owned and 1 <= int(tail) < replicates), f"{where}[{i}].name",
                   f"{e.name!r} is the name of replicate {tail} of {head!r} (replicates = {replicates}): rename it")

    ev = _build(EvalSpec, doc["evaluate"], "evaluate")
    _reraise("evaluate.sampler", SamplerConfig, ev.sampler, ev.sampler_steps, ev.eta)
    _check_refs(ev.policies, pnames, "evaluate.policies", "[[policy]]")
    _no_overlap(ev.seed, ev.episodes, collect, "evaluate.seed")

    rob = None
    if "robustness" in doc:
        rob = _build(RobustnessSpec, doc["robustness"], "robustness")
        _check_refs(rob.policies, set(ev.policies) or pnames, "robustness.policies", "evaluated policy")
        cnames: set[str] = set()
        for cname, specs in rob.conditions.items():
            w = f"robustness.conditions.{cname}"
            _check_name(cname, cnames, w)
            specs = validate([specs] if isinstance(specs, str) else specs, List(Str(), min_len=1), root=w)
            _reraise(w, parse_perturbations, specs)
            rob.conditions[cname] = specs
        rob.seed = ev.seed if rob.seed < 0 else rob.seed
        rob.episodes = rob.episodes or ev.episodes
        _no_overlap(rob.seed, rob.episodes, collect, "robustness.seed")

    imp = None
    if "importance" in doc:
        imp = _build(ImportanceSpec, doc["importance"], "importance")
        _check(bool(imp.policy), "importance.policy", "is missing: name the [[policy]] to analyse")
        _check_refs([imp.policy], pnames, "importance.policy", "[[policy]]")
        ImportanceConfig.check(imp, name=lambda key: f"importance.{key}")
        _no_overlap(imp.seed, imp.episodes, collect, "importance.seed")

    recipe = Recipe(name=name, task=task, collect=collect, train=train, policies=policies, evaluate=ev,
                    robustness=rob, importance=imp, description=top.get("description", ""),
                    workers=top.get("workers", 1), replicates=replicates, device=device, path=source, raw=doc)
    recipe.targets = _parse_targets(doc.get("target", []), recipe)
    _replicate(recipe)
    return recipe


def _parse_targets(raw_targets, recipe: Recipe) -> list[TargetSpec]:
    """[[target]] entries, checked against the policies, conditions and analyses the recipe runs."""
    evaluated, robust = recipe.eval_policies(), recipe.robust_policies()
    conditions = sorted(recipe.robustness.conditions) if recipe.robustness is not None else []
    targets = []
    for i, t in enumerate(raw_targets):
        w = f"target[{i}]"
        tg = _build(TargetSpec, t, w)
        need = lambda ok, fld, msg: _check(ok, f"{w}.{fld}", msg)  # noqa: E731
        targets.append(tg)
        if tg.kind == "wall-time":
            for fld in ("value", "over", "at_least"):
                need(getattr(tg, fld) in ("", None), fld, "is not used by a wall-time target: give at_most (minutes)")
            need(tg.at_most is not None and tg.at_most > 0, "at_most",
                 "is required for a wall-time target: the bound in minutes, > 0")
            continue
        need(tg.at_most is None, "at_most", f"is for wall-time targets; a {tg.kind} target takes at_least")
        need(bool(tg.value), "value", "is missing: it is required")
        need(tg.at_least is not None, "at_least", "is missing: it is required")
        for fld in ("value", "over") if tg.over else ("value",):
            ref = getattr(tg, fld)
            head, _, tail = ref.partition("@")
            if tg.kind == "success":
                _check_refs([head], evaluated, f"{w}.{fld}", "evaluated policy")
                need(not tail or tail in conditions, fld, f"names the condition {tail!r}, which is no "
                     f"[robustness.conditions] entry ({', '.join(conditions) or 'none'})")
                need(not tail or head in robust, fld, f"names {head!r} under a condition, but [robustness] does not run it")
            else:
                need(recipe.importance is not None, "kind", f"is {tg.kind}, but the recipe has no [importance] section")
                need(tail in ("pre", "post") and bool(head), fld, f"must be modality@pre or modality@post, got {ref!r}")
        need(tg.kind != "importance" or bool(tg.over), "over", "is required for an importance target (the ratio's reference)")
        need(tg.kind != "weight" or not tg.over, "over", "is not used by a weight target: at_least bounds the weight itself")
    return targets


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
    name = path.name.removesuffix(".toml")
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
