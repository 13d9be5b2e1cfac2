"""Run a recipe end to end: collect -> train experts and baselines -> routers / joint training -> compose
manifests -> evaluate -> robustness -> importance -> report, resuming from the ledger ``steps.json``;
``plan_recipe`` says what a run would do with each step, and why, writing nothing.

The run folder's layout, the ledger and when a step is skipped or a training resumes: docs/recipes.md."""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import functools
import json
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from consensus_cli.errors import ConsensusError
from consensus_cli.experiments.recipe import (CollectSpec, ImportanceSpec, PolicySpec, Recipe, TrainSpec, section_hash,
                                              train_config)
from consensus_cli.fileio import sha256_file, write_json_atomic, write_text_atomic
from consensus_cli.procs import cap_workers, machine_cpus, torch_threads, worker_initializer

LEDGER = "steps.json"
LEDGER_VERSION = 1
DATA = "data/demos.h5"
KIND_ORDER = ("collect", "train", "joint", "router", "compose", "eval", "robust", "importance", "report")
PARALLEL_KINDS = ("train", "joint", "router")  # trainings, run in processes when recipe.workers >= 2
# The order steps run in, stage by stage. Joint trainings and routers read only the data and the trained
# experts, never each other, so they share a stage: one pool runs both, the (longer) joint trainings first.
STAGES = (("collect",), ("train",), ("joint", "router"), ("compose",), ("eval",), ("robust",), ("importance",))


@dataclass
class Step:
    id: str  # e.g. train:rgb
    kind: str
    section: object  # what of the recipe this step depends on (hashed)
    inputs: list[str]  # paths relative to the run folder
    outputs: list[str]
    action: Callable  # module-level function (picklable), called as action(out_dir, **kwargs) -> dict | None
    kwargs: dict = field(default_factory=dict)


@dataclass
class StepOutcome:
    id: str
    status: str  # ran | skipped | not-selected
    seconds: float


# --- the steps, as functions of (run folder, the recipe entry they run) ---------------------------------
def _collect(out: Path, *, task: str, spec: CollectSpec) -> dict:
    from consensus_cli.data.dataset import write_dataset
    from consensus_cli.sim.collect import collect_demos

    res = collect_demos(task, spec.episodes, spec.seed, workers=spec.workers, env_kwargs=spec.env,
                        perturbations=list(spec.perturb), perturb_fraction=spec.perturb_fraction)
    write_dataset(out / DATA, res.episodes, task=task, env_args=res.env_args, valid_fraction=spec.valid_fraction,
                  seed=spec.seed, router_fraction=spec.router_fraction)
    info = {"demos": len(res.episodes), "failed_seeds": len(res.failed), "seeds": [res.tried[0], res.tried[-1]]}
    if spec.perturb:
        info["recovery_demos"] = res.env_args["recovery_perturbations"]["kept_perturbed"]
    return info


def training_state(out: Path, kind: str, name: str) -> Path:
    """Where a training step of ``kind`` (train, joint) saves the state it resumes from."""
    if kind == "train":
        return out / "experts" / f"{name}.st.state"  # train_expert's own: the expert file's name + .state
    return out / "policies" / name / "train.state"


def state_is_mine(state: Path, resume_key: str) -> bool:
    """Whether the saved training state was left by this very step: its key file holds the step's run key."""
    key_file = Path(f"{state}.key")
    return bool(resume_key) and state.is_file() and key_file.is_file() and key_file.read_text() == resume_key


@contextlib.contextmanager
def _resuming(out: Path, kind: str, name: str, resume_key: str):
    """Whether a training resumes from its saved state (only one this very step left; a stale state goes and the
    key is written for the run about to start); once the training is complete, the state and key go."""
    state = training_state(out, kind, name)
    resume = state_is_mine(state, resume_key)
    if not resume:
        state.unlink(missing_ok=True)
        if resume_key:
            state.parent.mkdir(parents=True, exist_ok=True)
            write_text_atomic(Path(f"{state}.key"), resume_key)
    yield resume
    state.unlink(missing_ok=True)
    Path(f"{state}.key").unlink(missing_ok=True)


def _losses(res) -> dict:
    return {"steps": res.steps, "train_loss": res.train_loss, "val_loss": res.val_loss}


def _train(out: Path, *, spec: TrainSpec, device: str = "auto", match_specs: list[dict] | None = None,
           resume_key: str = "", show_progress: bool = False) -> dict:
    from consensus_cli.training.train_expert import expert_parameters, train_expert

    parameters = None  # a matched baseline: the parameters of the named entries, counted from the data's shapes
    if match_specs:
        parameters = sum(expert_parameters(out / DATA, m["modality"], m["size"], m["K"], m["views"], m["fusion"],
                                           m["state_fields"]) for m in match_specs)
    with _resuming(out, "train", spec.name, resume_key) as resume:
        _, res = train_expert(out / DATA, spec.modality, out / "experts" / f"{spec.name}.st", size=spec.size,
                              num_subpolicies=spec.K, views=spec.views, fusion=spec.fusion, state_fields=spec.state_fields,
                              train_cfg=train_config(spec, device), camera_dropout=spec.camera_dropout,
                              tactile_noise=spec.tactile_noise, show_progress=show_progress, resume=resume,
                              parameters=parameters)
    return {**_losses(res), "resumed": resume, **({} if parameters is None else {"matched_parameters": parameters})}


def _router(out: Path, *, spec: PolicySpec, device: str = "auto", show_progress: bool = False) -> dict:
    from consensus_cli.policy.expert_file import load_expert
    from consensus_cli.training.train_composed import train_router

    prior = load_expert(out / "experts" / f"{spec.prior}.st") if spec.prior else None
    _, _, res = train_router([out / "experts" / f"{e}.st" for e in spec.experts], out / DATA,
                             out / "policies" / f"{spec.name}.router.st", variant=spec.variant,
                             train_cfg=train_config(spec, device), show_progress=show_progress, prior=prior,
                             prior_strength=spec.prior_strength, gate=spec.silence_gate(),
                             camera_dropout=spec.camera_dropout, tactile_noise=spec.tactile_noise)
    return {**_losses(res), "weights": res.history[-1].get("weights") if res.history else None,
            "weight_spread": res.extra.get("weight_spread")}


def _joint(out: Path, *, spec: PolicySpec, sampler: dict, device: str = "auto", resume_key: str = "",
           show_progress: bool = False) -> dict:
    from consensus_cli.diffusion import SamplerConfig
    from consensus_cli.training.train_composed import train_joint

    with _resuming(out, "joint", spec.name, resume_key) as resume:
        _, res = train_joint(out / DATA, spec.modalities, out / "policies" / spec.name, router=spec.router,
                             variant=spec.variant, expert_loss_weight=spec.expert_loss_weight, size=spec.size,
                             num_subpolicies=spec.K, train_cfg=train_config(spec, device),
                             sampler=SamplerConfig(**sampler), show_progress=show_progress,
                             init=[out / "experts" / f"{e}.st" for e in spec.init] or None,
                             state_fields=spec.state_fields, gate=spec.silence_gate(),
                             camera_dropout=spec.camera_dropout, tactile_noise=spec.tactile_noise, resume=resume)
    return {**_losses(res), "resumed": resume}


def _compose(out: Path, *, spec: PolicySpec, sampler: dict, n_action_steps: int) -> dict:
    from consensus_cli.diffusion import SamplerConfig
    from consensus_cli.training.compose import compose

    files, router = _policy_files(spec)
    weights = [1.0] if spec.kind == "expert" else (list(spec.weights) if spec.kind == "manual" else None)
    if spec.kind == "joint" and router is None:
        weights = [1.0 / len(files)] * len(files)
    c = compose([out / f for f in files], out / "policies" / f"{spec.name}.json", weights=weights,
                router=None if router is None else out / router, sampler=SamplerConfig(**sampler),
                n_action_steps=n_action_steps, prior=out / "experts" / f"{spec.prior}.st" if spec.prior else None,
                prior_strength=spec.prior_strength, gate=spec.silence_gate())
    if router is not None and c.router_variant is not None and c.router_variant != spec.variant:
        raise ConsensusError(f"compose {spec.name}: the router file {router} is a {c.router_variant} router, the "
                             f"recipe says {spec.variant}")
    return {"experts": [f.modality for f in c.experts]}


def _rollouts(out: Path, *, name: str, result: str, task: str, episodes: int, seed: int, workers: int, env: dict,
              perturbations: list[str], condition: str | None = None, device: str = "auto") -> dict:
    from consensus_cli.evaluation.rollout import run_rollouts
    from consensus_cli.evaluation.shards import eval_device
    from consensus_cli.policy.composed import load_policy

    manifest = out / "policies" / f"{name}.json"
    dev = eval_device(device)  # the policy on the recipe's device; lockstep env workers stay on the CPU
    policy = load_policy(manifest, device=dev)
    factory = functools.partial(load_policy, str(manifest), device=dev) if workers > 1 else None
    t0 = time.perf_counter()
    summary, _ = run_rollouts(None if factory else policy, policy_factory=factory, task=task, episodes=episodes,
                              seed=seed, perturbations=perturbations, workers=workers, env_kwargs=env,
                              train_seeds=policy.train_seeds)
    d = {"policy": name, "condition": condition or "unperturbed", "manifest": f"policies/{name}.json",
         "parameters": policy.parameters, "experts": list(policy.modalities),
         "sampler": dict(dataclasses.asdict(policy.sampler)), "env_overrides": env,
         "rollout_wall_s": round(time.perf_counter() - t0, 2), **summary.to_dict()}
    write_json_atomic(out / result, d)
    return {"success_rate": d["success_rate"]}


def _importance(out: Path, *, spec: ImportanceSpec, task: str, device: str = "auto") -> dict:
    from consensus_cli.evaluation.importance import run_importance

    summary = run_importance(out / "policies" / f"{spec.policy}.json", task=task, cfg=spec,
                             out_dir=out / "importance", device=device)
    return {"pre_contact": summary.get("pre_contact"), "post_contact": summary.get("post_contact")}


def _report(out: Path, *, recipe_path: str) -> dict:
    from consensus_cli.experiments.recipe import load_recipe
    from consensus_cli.experiments.report import write_report

    write_report(load_recipe(recipe_path), out)
    return {}


# --- building the step graph ----------------------------------------------------------------------
def _policy_files(p: PolicySpec) -> tuple[list[str], str | None]:
    """(expert files, router file or None) a policy's manifest binds, relative to the run folder."""
    if p.kind != "joint":
        experts = [p.expert] if p.kind == "expert" else p.experts
        return [f"experts/{e}.st" for e in experts], f"policies/{p.name}.router.st" if p.kind == "router" else None
    from consensus_cli.training.train_expert import split_modality_spec

    stems = [m if ":" not in m else "_".join(split_modality_spec(m)[1]) for m in p.modalities]
    files = [f"policies/{p.name}/{s}.st" for s in stems]
    return files, (f"policies/{p.name}/policy.router.st" if p.router == "learned" else None)


MATCHED_FIELDS = ("modality", "size", "K", "views", "fusion", "state_fields")


def build_steps(recipe: Recipe, *, show_progress: bool = False) -> list[Step]:
    """The recipe's steps in order. A step's section is the recipe entry it runs (the spec itself), so changing
    any field of it reruns the step and every step that reads its outputs."""
    dev = dict(device=recipe.device, show_progress=show_progress)  # where and how steps run, not what they compute
    steps = [Step("collect", "collect", {"task": recipe.task, **dataclasses.asdict(recipe.collect), "workers": None},
                  [], [DATA], _collect, dict(task=recipe.task, spec=recipe.collect))]
    for t in recipe.train:
        sec = dataclasses.asdict(t)
        if t.match_params:  # the matched entries' networks are part of what this one trains
            sec["match_specs"] = [{k: getattr(recipe.trained(n), k) for k in MATCHED_FIELDS} for n in t.match_params]
        steps.append(Step(f"train:{t.name}", "train", sec, [DATA], [f"experts/{t.name}.st"], _train,
                          dict(spec=t, match_specs=sec.get("match_specs"), **dev)))
    ev = recipe.evaluate
    sampler = dict(kind=ev.sampler, steps=ev.sampler_steps, eta=ev.eta)
    for p in recipe.policies:
        files, router = _policy_files(p)
        spec, routers = dataclasses.asdict(p), [router] if router else []
        prior = [f"experts/{p.prior}.st"] if p.prior else []
        if p.kind == "joint":
            init = [f"experts/{e}.st" for e in p.init]
            steps.append(Step(f"joint:{p.name}", "joint", {**spec, "sampler": sampler}, [DATA] + init,
                              files + routers + [f"policies/{p.name}/policy.json"], _joint,
                              dict(spec=p, sampler=sampler, **dev)))
        if p.kind == "router":
            steps.append(Step(f"router:{p.name}", "router", spec, [DATA] + files + prior, routers, _router,
                              dict(spec=p, **dev)))
        steps.append(Step(f"compose:{p.name}", "compose", {**spec, "sampler": sampler, "n_action_steps": ev.n_action_steps},
                          files + prior + routers, [f"policies/{p.name}.json"], _compose,
                          dict(spec=p, sampler=sampler, n_action_steps=ev.n_action_steps)))
    ev_sec = {"task": recipe.task, "episodes": ev.episodes, "seed": ev.seed, "env": ev.env}
    run = dict(task=recipe.task, workers=ev.workers, env=ev.env, device=recipe.device)

    def rollouts(sid: str, name: str, sec: dict, cond: str | None = None, specs: Sequence[str] = ()) -> None:
        res = f"results/{name}.json" if cond is None else f"results/robustness/{name}__{cond}.json"
        kw = dict(name=name, result=res, episodes=sec["episodes"], seed=sec["seed"], perturbations=list(specs), **run)
        steps.append(Step(sid, sid.split(":")[0], sec, [f"policies/{name}.json"], [res], _rollouts,
                          {**kw, **({} if cond is None else {"condition": cond})}))

    for name in recipe.eval_policies():
        rollouts(f"eval:{name}", name, ev_sec)
    rob = recipe.robustness
    for name in recipe.robust_policies():
        for cond, specs in rob.conditions.items():
            sec = {**ev_sec, "episodes": rob.episodes, "seed": rob.seed, "perturb": specs}
            rollouts(f"robust:{name}:{cond}", name, sec, cond, specs)
    if recipe.importance is not None:
        imp = recipe.importance
        steps.append(Step("importance", "importance", {"task": recipe.task, **dataclasses.asdict(imp)},
                          [f"policies/{imp.policy}.json"], ["importance/importance.json"], _importance,
                          dict(spec=imp, task=recipe.task, device=recipe.device)))
    return steps


def report_step(recipe: Recipe, ledger: "Ledger", steps: Sequence[Step]) -> Step:
    """The report reads every result and the measured step times, so both are part of its section."""
    from consensus_cli.experiments.report import report_inputs

    timings = {s.id: ledger.data["steps"].get(s.id, {}).get("seconds") for s in steps}
    return Step("report", "report", {"recipe": recipe.raw, "timings": timings}, report_inputs(recipe),
                ["report.md", "plots/success.png"], _report, dict(recipe_path=str(Path(recipe.path).resolve())))


# --- the ledger -------------------------------------------------------------------------------------
class Ledger:
    """steps.json: per step, its section's hash, its inputs' and outputs' SHA-256, its wall time."""

    def __init__(self, out: Path, recipe: Recipe):
        self.path, self.out = out / LEDGER, out
        try:
            data = json.loads(self.path.read_text()) if self.path.is_file() else {}
        except ValueError:
            data = {}
        if data.get("version") != LEDGER_VERSION:
            data = {}
        self.data = {"version": LEDGER_VERSION, "recipe": recipe.name, "recipe_path": recipe.path,
                     "steps": data.get("steps", {}), "files": data.get("files", {}), "last_run": {}}

    def hashes(self, rels: Sequence[str]) -> dict[str, str | None]:
        """SHA-256 of run-folder files (None: missing), cached by (size, mtime) so big files are hashed once."""
        out = {}
        for rel in rels:
            p, cached = self.out / rel, self.data["files"].get(rel)
            if not p.is_file():
                out[rel] = None
                continue
            st = p.stat()
            if not (cached and cached["size"] == st.st_size and cached["mtime_ns"] == st.st_mtime_ns):
                cached = self.data["files"][rel] = {"sha256": sha256_file(p), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
            out[rel] = cached["sha256"]
        return out

    def why_stale(self, step: Step) -> str | None:
        """Why ``step`` must run (never ran, its recipe section or an input changed, an output is missing or
        changed), or None when it is up to date."""
        e = self.data["steps"].get(step.id)
        if not e:
            return "never ran"
        if e.get("section") != section_hash(step.section):
            return "its recipe section changed"
        inputs = self.hashes(step.inputs)
        if e.get("inputs") != inputs:
            changed = [r for r in step.inputs if (e.get("inputs") or {}).get(r) != inputs[r]]
            return f"input {changed[0] if changed else 'list'} changed"
        outs = self.hashes(step.outputs)
        missing = [r for r, h in outs.items() if h is None]
        if missing:
            return f"output {missing[0]} is missing"
        return None if e.get("outputs") == outs else "an output changed since it ran"

    def run_key(self, step: Step) -> str:
        """What the step's outputs will be up to date with: its section and its inputs' hashes."""
        return json.dumps({"section": section_hash(step.section), "inputs": self.hashes(step.inputs)}, sort_keys=True)

    def record(self, step: Step, seconds: float, info: dict | None) -> None:
        self.data["steps"][step.id] = {
            "section": section_hash(step.section), "inputs": self.hashes(step.inputs),
            "outputs": self.hashes(step.outputs), "seconds": round(seconds, 3),
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S"), "info": json.loads(json.dumps(info or {}, default=str)),
        }
        self.data["last_run"][step.id] = "ran"
        self.save()

    def save(self) -> None:
        write_json_atomic(self.path, self.data)


def _in_process(action: Callable, out: str, kwargs: dict, threads: int):
    """Worker entry point for parallel trainings: few threads each, so processes share the cores."""
    import torch

    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    info = action(Path(out), **kwargs)
    return info, time.perf_counter() - t0


# --- the runner ---------------------------------------------------------------------------------
def _selected(step: Step, only: Sequence[str]) -> bool:
    return not only or step.id in only or step.kind in only


def check_only(steps: Sequence[Step], only: Sequence[str]) -> None:
    """--only names steps (``train:rgb``) or kinds (``eval``) of this recipe; anything else is one clear error."""
    known = {s.id for s in steps} | set(KIND_ORDER)
    for o in only:
        if o not in known:
            raise ConsensusError(f"--only {o!r} names no step of this recipe; steps are: "
                                 f"{', '.join(s.id for s in steps)}, report (or a kind: {', '.join(KIND_ORDER)})")


def parallel_workers(recipe: Recipe, stage: Sequence[str], n_steps: int) -> int:
    """How many processes run the ``n_steps`` steps of a stage side by side (1: in the runner, one by one)."""
    return min(recipe.workers, n_steps) if set(stage) <= set(PARALLEL_KINDS) and n_steps >= 2 else 1


def training_threads(recipe: Recipe) -> int:
    """The torch threads every training of the recipe runs with, alone or beside others: the cores shared by the
    recipe's workers. Fixed per recipe because a CPU training's numbers depend on its thread count (kernels
    split their sums by thread), so a training that runs alone (``--only``, the last one of a stage, one
    resumed) gives the same weights as one that ran beside another."""
    return max(1, machine_cpus() // max(1, recipe.workers))


def run_recipe(recipe: Recipe, out: str | os.PathLike, *, only: Sequence[str] = (), force: bool = False,
               log: Callable[[str], None] = print, show_progress: bool = False) -> list[StepOutcome]:
    """Run (or resume) a recipe into `out`; returns what each step did."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    steps = build_steps(recipe, show_progress=show_progress and recipe.workers == 1)
    check_only(steps, only)
    ledger = Ledger(out, recipe)
    ledger.data["step_ids"] = [s.id for s in steps]  # the report's wall time: which steps the recipe has
    outcomes: list[StepOutcome] = []
    t_all = time.perf_counter()

    def pending(step: Step) -> bool:
        if not _selected(step, only):
            status = "not-selected"
        elif force or ledger.why_stale(step):
            missing = [i for i in step.inputs if not (out / i).is_file()]
            if missing and step.kind != "report":  # the report marks missing results as not run
                raise ConsensusError(f"step {step.id} needs {', '.join(missing)} in {out}, which an earlier step "
                                     "writes: run the recipe without --only (or include that step)")
            return True
        else:
            status = "skipped"
            log(f"skip  {step.id} (up to date; took {ledger.data['steps'][step.id]['seconds']:.1f} s when it ran)")
        outcomes.append(StepOutcome(step.id, status, 0.0))
        ledger.data["last_run"][step.id] = status
        return False

    def finish(step: Step, seconds: float, info) -> None:
        ledger.record(step, seconds, info)
        outcomes.append(StepOutcome(step.id, "ran", seconds))
        log(f"done  {step.id} in {seconds:.1f} s")

    def kwargs_of(step: Step) -> dict:
        return {**step.kwargs, "resume_key": ledger.run_key(step)} if step.kind in ("train", "joint") else step.kwargs

    for stage in STAGES + (("report",),):
        todo = [report_step(recipe, ledger, steps)] if stage == ("report",) else [s for s in steps if s.kind in stage]
        todo = sorted((s for s in todo if pending(s)), key=lambda s: stage.index(s.kind))
        n = parallel_workers(recipe, stage, len(todo))
        if n == 1:
            for s in todo:
                log(f"run   {s.id} ...")
                t0 = time.perf_counter()
                with torch_threads(training_threads(recipe)) if s.kind in PARALLEL_KINDS else contextlib.nullcontext():
                    info = s.action(out, **kwargs_of(s))
                finish(s, time.perf_counter() - t0, info)
            continue
        n = cap_workers(n, len(todo), flag="the recipe's workers", what="trainings in this stage")
        log(f"run   {', '.join(s.id for s in todo)} in {n} processes ...")
        t_group = time.perf_counter()
        with cf.ProcessPoolExecutor(n, mp_context=mp.get_context("spawn"), initializer=worker_initializer()) as pool:
            futs = {pool.submit(_in_process, s.action, str(out), kwargs_of(s), training_threads(recipe)): s for s in todo}
            for f in cf.as_completed(futs):
                info, seconds = f.result()
                finish(futs[f], seconds, info)
        # the steps overlapped: the report counts the group's wall time once, not the sum of its steps
        group = {"group": f"{'+'.join(stage)} x{len(todo)} @ {time.strftime('%H:%M:%S')}",
                 "group_wall_s": round(time.perf_counter() - t_group, 3)}
        for s in todo:
            ledger.data["steps"][s.id].update(group)
        ledger.save()
    ledger.data["last_invocation_s"] = round(time.perf_counter() - t_all, 2)
    ledger.save()
    return outcomes


# --- the plan: what run_recipe would do, and why (--plan) ---------------------------------------------
@dataclass
class PlannedStep:
    id: str
    kind: str
    state: str  # up to date | resume | run | blocked (an input no step writes) | not selected
    reason: str = ""
    done_steps: int = 0  # resume: optimizer steps already done


def saved_step(state: Path, run_key: str) -> int | None:
    """The step a training would resume from (the runner resumes only from a state this very step left)."""
    from consensus_cli.policy.checkpoint import TRAIN_STATE_KIND, read_meta

    if not state_is_mine(state, run_key):
        return None
    try:
        return int(read_meta(state, TRAIN_STATE_KIND, "training state").get("step", 0))
    except (ConsensusError, TypeError, ValueError):
        return None


def plan_recipe(recipe: Recipe, out: str | os.PathLike, *, only: Sequence[str] = (),
                force: bool = False) -> tuple[list[PlannedStep], list[Step]]:
    """What `consensus run` would do with each step now, and why: read from the run folder as `run_recipe` reads
    it (the ledger, the saved training states); nothing is written."""
    out = Path(out)
    steps = build_steps(recipe)
    check_only(steps, only)
    ledger = Ledger(out, recipe)
    rewritten: set[str] = set()  # outputs that this run writes anew
    planned: list[PlannedStep] = []
    for s in steps + [report_step(recipe, ledger, steps)]:
        stale_input = next((i for i in s.inputs if i in rewritten), None)
        why = ledger.why_stale(s)
        ps = PlannedStep(s.id, s.kind, "run", why or "")
        if not _selected(s, only):
            ps.state, ps.reason = "not selected", ""
        elif force:
            ps.reason = "--force"
        elif stale_input is not None:  # its inputs change: no saved state can match them
            ps.reason = why if why == "never ran" else f"an earlier step rewrites {stale_input}"
        elif why is None:
            ps.state = "up to date"
        elif s.kind in ("train", "joint"):
            spec = s.kwargs["spec"]
            done = saved_step(training_state(out, s.kind, spec.name), ledger.run_key(s))
            if done:
                ps.state, ps.done_steps = "resume", done
                ps.reason = f"{why}; continues from its saved state at step {done} of {spec.steps}"
        if ps.state in ("run", "resume"):
            missing = [i for i in s.inputs if i not in rewritten and not (out / i).is_file()]
            if missing and s.kind != "report":  # the report marks missing results as not run
                ps.state, ps.reason = "blocked", f"needs {missing[0]}, which no selected step writes: the run stops here"
            rewritten.update(s.outputs)
        planned.append(ps)
    return planned, steps
