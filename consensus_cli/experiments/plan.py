"""`consensus run --plan`: what a run would do with each step, and why, read from the run folder as `run` reads
it (the ledger, the saved training states); nothing is written. ``--estimate`` adds each step's cost measured on
this machine (docs/recipes.md): trainings at their networks' timed steps, rollouts, collection and importance as
upper bounds (every episode to the time limit), parallel stages scheduled as the runner schedules them.
"""

from __future__ import annotations

import dataclasses
import math
import os
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import torch

from consensus_cli.errors import ConsensusError
from consensus_cli.evaluation.bench import NetSpec, build_expert, net_parameters, random_inputs, training_step_fn
from consensus_cli.experiments.pipeline import (PARALLEL_KINDS, STAGES, Ledger, Step, _selected, build_steps,
                                                check_only, parallel_workers, report_step, state_is_mine,
                                                training_state, training_threads)
from consensus_cli.experiments.recipe import PolicySpec, Recipe, TrainSpec
from consensus_cli.procs import torch_threads


@dataclass
class PlannedStep:
    id: str
    kind: str
    state: str  # up to date | resume | run | blocked (an input no step writes) | not selected
    reason: str = ""
    seconds: float | None = None  # estimated wall time of the step (None: not estimated)
    upper_bound: bool = False  # rollouts: every episode counted to the time limit (an upper estimate)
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
    """What `consensus run` would do with each step now, and why; reads the run folder, writes nothing."""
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


# --- the cost model ---------------------------------------------------------------------------------
def _sim_shapes(recipe: Recipe) -> dict[str, tuple]:
    """{observation key: per-step shape} as the recipe's task records them."""
    from consensus_cli.sim.registry import task_configs

    return task_configs(recipe.task, **recipe.collect.env)[1].observation_shapes()


def net_of_train(t: TrainSpec, recipe: Recipe) -> NetSpec:
    """A [[train]] entry's network; a matched baseline (match_params) scaled as train_expert scales it."""
    net = NetSpec(t.modality, t.K, t.size, t.fusion, t.views, tuple(t.state_fields))
    if t.match_params:
        shapes, where = _sim_shapes(recipe), f"the {recipe.task} simulator"
        target = sum(net_parameters(net_of_train(recipe.trained(n), recipe), shapes, where) for n in t.match_params)
        net = dataclasses.replace(net, parameters=target)
    return net


def policy_nets(recipe: Recipe, p: PolicySpec) -> list[NetSpec]:
    """The expert networks a policy runs at every denoising step."""
    names = [p.expert] if p.kind == "expert" else p.init if p.kind == "joint" else p.experts + ([p.prior] if p.prior else [])
    if names:
        return [net_of_train(recipe.trained(e), recipe) for e in names]
    return [NetSpec(m, p.K, p.size, "none", "modality", tuple(p.state_fields)) for m in p.modalities]


class CostModel:
    """Measured seconds per call on this machine, each configuration timed once (median of ``timed_steps`` calls
    after a warm-up call)."""

    def __init__(self, recipe: Recipe, timed_steps: int = 3, log: Callable[[str], None] = lambda m: None):
        self.recipe, self.timed_steps, self.log = recipe, int(timed_steps), log
        self.shapes = _sim_shapes(recipe)
        self._experts: dict[NetSpec, torch.nn.Module] = {}
        self._cache: dict = {}

    def _timed(self, what: str, key: tuple, net: NetSpec, batch_size: int, threads: int, make: Callable) -> float:
        """Seconds of one call of ``make(expert, obs, act)``, an expert of ``net`` on random inputs."""
        if key not in self._cache:
            self.log(f"timing {what} ...")
            if net not in self._experts:
                self._experts[net] = build_expert(net, self.shapes, f"the {self.recipe.task} simulator")
            expert = self._experts[net]
            fn = make(expert, *random_inputs(expert, self.shapes, batch_size))
            with torch_threads(max(1, threads)):
                times = []
                for _ in range(self.timed_steps + 1):
                    t0 = time.perf_counter()
                    fn()
                    times.append(time.perf_counter() - t0)
            self._cache[key] = statistics.median(times[1:])  # the first call warms the allocator up
        return self._cache[key]

    def train_step(self, net: NetSpec, batch_size: int, noise_draws: int, threads: int) -> float:
        """One optimizer step (loss, backward, clipping, AdamW) of an expert training."""
        return self._timed(f"a training step of {net.modality} ({net.size}, K={net.K}, batch {batch_size}, "
                           f"{noise_draws} draw(s), {threads} thread(s))", ("train", net, batch_size, noise_draws, threads),
                           net, batch_size, threads, lambda e, obs, act: training_step_fn(e, obs, act, noise_draws))

    def forward(self, net: NetSpec, batch_size: int, threads: int) -> float:
        """A no-gradient loss of a frozen expert (what a router step or a validation batch asks of it)."""
        def make(expert, obs, act):
            gen = torch.Generator().manual_seed(0)

            @torch.no_grad()
            def fwd():
                expert.eval()
                expert.loss(obs, act, gen)
            return fwd

        return self._timed(f"a frozen {net.modality} expert's forward pass (batch {batch_size})",
                           ("forward", net, batch_size, threads), net, batch_size, threads, make)

    def chunk(self, nets: Sequence[NetSpec], sampler_steps: int) -> float:
        """One action chunk at batch 1 (one thread, as a rollout worker): every expert encodes its observation once
        and runs its sub-policies at each denoising step."""
        def make(expert, obs, _):
            a = torch.zeros(1, expert.cfg.horizon, expert.cfg.action_dim)
            k = torch.zeros(1, dtype=torch.long)

            @torch.no_grad()
            def one():
                expert.eval()
                conds = expert.conditions(expert.normalize_obs(obs))
                for _ in range(sampler_steps):
                    expert.eps(a, k, conds)
            return one

        return sum(self._timed(f"a {n.modality} expert's chunk ({sampler_steps} denoising steps)",
                               ("chunk", n, sampler_steps), n, 1, 1, make) for n in nets)

    def episode_env_s(self, overrides: dict) -> tuple[float, int]:
        """(seconds of an episode's env to the time limit with these overrides, its control steps); the stepping
        itself is timed once, without them."""
        from consensus_cli.sim import make_env
        from consensus_cli.sim.bench import benchmark_env

        if "env" not in self._cache:
            self.log("timing env steps ...")
            self._cache["env"] = benchmark_env(steps=40, task=self.recipe.task)
        b = self._cache["env"]
        env = make_env(self.recipe.task, **overrides)
        steps = int(env.max_steps)
        env.close()
        return (b["ms_per_reset"] + steps * b["ms_per_step"]) / 1000.0, steps


VALIDATIONS = 6  # the trainer validates before the first step and after every fifth of the run


def step_seconds(cost: CostModel, recipe: Recipe, step: Step, done_steps: int, threads: int) -> tuple[float, bool]:
    """(estimated seconds, whether it is an upper bound) of one step."""
    from consensus_cli.training.trainer import TrainConfig

    kw, ev = step.kwargs, recipe.evaluate
    if step.kind in ("train", "router", "joint"):
        spec = kw["spec"]
        nets = [net_of_train(spec, recipe)] if step.kind == "train" else policy_nets(recipe, spec)
        forward = sum(cost.forward(n, spec.batch_size, threads) for n in nets)
        one = forward if step.kind == "router" else sum(cost.train_step(n, spec.batch_size, spec.noise_draws, threads)
                                                        for n in nets)
        validations = VALIDATIONS * math.ceil(TrainConfig().val_max_samples / spec.batch_size) * forward
        return one * max(0, spec.steps - done_steps) + validations, False
    if step.kind in ("eval", "robust"):
        env_s, max_steps = cost.episode_env_s(kw["env"])
        chunk = cost.chunk(policy_nets(recipe, recipe.policy(kw["name"])), ev.sampler_steps)
        serial = any(str(s).split(":")[0] == "reposition" for s in kw["perturbations"])  # carried across episodes
        workers = 1 if serial else max(1, min(kw["workers"], kw["episodes"]))
        return math.ceil(kw["episodes"] / workers) * (env_s + math.ceil(max_steps / ev.n_action_steps) * chunk), True
    if step.kind == "collect":
        c = kw["spec"]
        return math.ceil(c.episodes / 0.9 / max(1, c.workers)) * cost.episode_env_s(c.env)[0], True  # a few seeds fail
    if step.kind == "importance":
        imp = recipe.importance
        env_s, max_steps = cost.episode_env_s({})
        steps = min(max_steps, imp.max_steps) if imp.max_steps else max_steps
        nets = policy_nets(recipe, recipe.policy(imp.policy))
        chunk = cost.chunk(nets, ev.sampler_steps)
        per_step = chunk / ev.n_action_steps + (1 + len(nets) * imp.draws) * chunk / imp.stride
        return imp.episodes * (env_s * steps / max_steps + steps * per_step), True
    return 0.0, False  # compose, report: seconds at most


def _makespan(durations: Sequence[float], workers: int) -> float:
    """Wall time of jobs taken in order by the first free of `workers` workers."""
    free = [0.0] * max(1, workers)
    for d in durations:
        free[free.index(min(free))] += d
    return max(free)


def estimate_plan(recipe: Recipe, planned: list[PlannedStep], steps: list[Step], *,
                  log: Callable[[str], None] = lambda m: None, timed_steps: int = 3) -> float:
    """Fill in each step's estimate; returns the estimated wall time of the whole run in seconds."""
    cores = os.cpu_count() or 1
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    if load >= 0.5 * cores:
        log(f"note: the machine is busy (load {load:.1f} on {cores} cores): the timings, and so the estimates, "
            "come out slower than on an idle machine")
    cost = CostModel(recipe, timed_steps=timed_steps, log=log)
    by_id = {s.id: s for s in steps}
    total = 0.0
    for stage in STAGES:
        todo = [ps for ps in planned if ps.kind in stage and ps.state in ("run", "resume")]
        todo.sort(key=lambda ps: stage.index(ps.kind))  # the runner's order within a stage
        n = parallel_workers(recipe, stage, len(todo))
        threads = training_threads(recipe) if set(stage) <= set(PARALLEL_KINDS) else torch.get_num_threads()
        for ps in todo:
            ps.seconds, ps.upper_bound = step_seconds(cost, recipe, by_id[ps.id], ps.done_steps, threads)
        if n > 1:
            log(f"note: {len(todo)} {'/'.join(stage)} steps share {n} processes; timed one at a time, so side by "
                "side (sharing caches and the memory bus) they can take longer than estimated")
        total += _makespan([ps.seconds for ps in todo], n)
    for ps in planned:
        if ps.kind in ("compose", "report") and ps.state == "run":
            ps.seconds = 0.0
    return total


def format_seconds(s: float | None, upper_bound: bool = False) -> str:
    if s is None:
        return ""
    text = f"{s:.0f} s" if s < 90 else (f"{s / 60:.1f} min" if s < 5400 else f"{s / 3600:.2f} h")
    return text + (" (limit)" if upper_bound else "")
