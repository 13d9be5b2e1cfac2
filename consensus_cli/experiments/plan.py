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


# --- the cost model: each network's calls timed once on this machine, multiplied out ---------------------
def _sim_shapes(recipe: Recipe) -> dict[str, tuple]:
    """{observation key: per-step shape} as the recipe's task records them."""
    from consensus_cli.sim.registry import task_configs

    return task_configs(recipe.task, **recipe.collect.env)[1].observation_shapes()


def net_of_train(t: TrainSpec, recipe: Recipe) -> NetSpec:
    """A [[train]] entry's network; a matched baseline (match_params) scaled as train_expert scales it."""
    net = NetSpec(t.modality, t.K, t.size, t.fusion, t.views, tuple(t.state_fields))
    if not t.match_params:
        return net
    shapes, where = _sim_shapes(recipe), f"the {recipe.task} simulator"
    target = sum(net_parameters(net_of_train(recipe.trained(n), recipe), shapes, where) for n in t.match_params)
    return dataclasses.replace(net, parameters=target)


def policy_nets(recipe: Recipe, p: PolicySpec) -> list[NetSpec]:
    """The expert networks a policy runs at every denoising step."""
    names = [p.expert] if p.kind == "expert" else p.init if p.kind == "joint" else p.experts + ([p.prior] if p.prior else [])
    if names:
        return [net_of_train(recipe.trained(e), recipe) for e in names]
    return [NetSpec(m, p.K, p.size, "none", "modality", tuple(p.state_fields)) for m in p.modalities]


class CostModel:
    """Seconds per call on this machine: each (call, network, batch, threads) timed once, the median of
    ``timed_steps`` calls after a warm-up call, on random inputs of the task's shapes."""

    def __init__(self, recipe: Recipe, timed_steps: int = 3, log: Callable[[str], None] = lambda m: None):
        self.recipe, self.timed_steps, self.log = recipe, int(timed_steps), log
        self.shapes, self._cache, self._experts = _sim_shapes(recipe), {}, {}

    def seconds(self, call: str, net: NetSpec, batch_size: int = 1, noise_draws: int = 1, threads: int = 1,
                denoising_steps: int = 1) -> float:
        """``call``: train (an optimizer step), forward (a frozen expert's loss, as a router step or a validation
        batch asks of it) or chunk (encode once, then ``denoising_steps`` noise predictions at batch 1)."""
        key = (call, net, batch_size, noise_draws, threads, denoising_steps)
        if key not in self._cache:
            self.log(f"timing a {call} call of {net.modality} ({net.size}, K={net.K}, batch {batch_size}) ...")
            if net not in self._experts:  # one network per configuration, whichever calls it is timed for
                self._experts[net] = build_expert(net, self.shapes, f"the {self.recipe.task} simulator")
            expert = self._experts[net]
            obs, act = random_inputs(expert, self.shapes, batch_size)
            gen = torch.Generator().manual_seed(0)
            fn = training_step_fn(expert, obs, act, noise_draws) if call == "train" else None

            @torch.no_grad()
            def frozen():
                expert.eval()
                if call == "forward":
                    return expert.loss(obs, act, gen)
                conds, a = expert.conditions(expert.normalize_obs(obs)), torch.zeros_like(act)
                for _ in range(denoising_steps):
                    expert.eps(a, torch.zeros(batch_size, dtype=torch.long), conds)

            with torch_threads(max(1, threads)):
                times = []
                for _ in range(self.timed_steps + 1):
                    t0 = time.perf_counter()
                    (fn or frozen)()
                    times.append(time.perf_counter() - t0)
            self._cache[key] = statistics.median(times[1:])  # the first call warms the allocator up
        return self._cache[key]

    def episode_env_s(self, overrides: dict) -> tuple[float, int]:
        """(seconds of an episode's env to the time limit with these overrides, its control steps)."""
        from consensus_cli.sim import make_env
        from consensus_cli.sim.bench import benchmark_env

        if "env" not in self._cache:
            self.log("timing env steps ...")
            self._cache["env"] = benchmark_env(steps=40, task=self.recipe.task)
        b, env = self._cache["env"], make_env(self.recipe.task, **overrides)
        steps = int(env.max_steps)
        env.close()
        return (b["ms_per_reset"] + steps * b["ms_per_step"]) / 1000.0, steps


VALIDATIONS = 6  # the trainer validates before the first step and after every fifth of the run


def step_seconds(cost: CostModel, recipe: Recipe, step: Step, done_steps: int, threads: int) -> tuple[float, bool]:
    """(estimated seconds, whether it is an upper bound: rollouts with every episode to the time limit) of a step."""
    from consensus_cli.training.trainer import TrainConfig

    kw, ev = step.kwargs, recipe.evaluate
    chunk = lambda name: sum(cost.seconds("chunk", n, denoising_steps=ev.sampler_steps)  # noqa: E731
                             for n in policy_nets(recipe, recipe.policy(name)))
    if step.kind in ("train", "router", "joint"):
        spec = kw["spec"]
        nets = [net_of_train(spec, recipe)] if step.kind == "train" else policy_nets(recipe, spec)
        forward = sum(cost.seconds("forward", n, spec.batch_size, threads=threads) for n in nets)
        one = forward if step.kind == "router" else sum(
            cost.seconds("train", n, spec.batch_size, spec.noise_draws, threads) for n in nets)
        validations = VALIDATIONS * math.ceil(TrainConfig().val_max_samples / spec.batch_size) * forward
        return one * max(0, spec.steps - done_steps) + validations, False
    if step.kind in ("eval", "robust"):
        env_s, max_steps = cost.episode_env_s(kw["env"])
        serial = any(str(s).split(":")[0] == "reposition" for s in kw["perturbations"])  # carried across episodes
        workers = 1 if serial else max(1, min(kw["workers"], kw["episodes"]))
        return math.ceil(kw["episodes"] / workers) * (env_s + math.ceil(max_steps / ev.n_action_steps) * chunk(kw["name"])), True
    if step.kind == "collect":
        c = kw["spec"]
        return math.ceil(c.episodes / 0.9 / max(1, c.workers)) * cost.episode_env_s(c.env)[0], True  # a few seeds fail
    if step.kind == "importance":
        imp = recipe.importance
        env_s, max_steps = cost.episode_env_s({})
        steps = min(max_steps, imp.max_steps) if imp.max_steps else max_steps
        per_chunk, nets = chunk(imp.policy), len(policy_nets(recipe, recipe.policy(imp.policy)))
        per_step = per_chunk / ev.n_action_steps + (1 + nets * imp.draws) * per_chunk / imp.stride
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
    """Fill in each step's estimate; returns the estimated wall time of the whole run in seconds. Steps are timed
    one at a time, so side by side (sharing caches and the memory bus) they can take longer."""
    cost, by_id, total = CostModel(recipe, timed_steps=timed_steps, log=log), {s.id: s for s in steps}, 0.0
    for stage in STAGES:
        todo = sorted((ps for ps in planned if ps.kind in stage and ps.state in ("run", "resume")),
                      key=lambda ps: stage.index(ps.kind))  # the runner's order within a stage
        threads = training_threads(recipe) if set(stage) <= set(PARALLEL_KINDS) else torch.get_num_threads()
        for ps in todo:
            ps.seconds, ps.upper_bound = step_seconds(cost, recipe, by_id[ps.id], ps.done_steps, threads)
        n = parallel_workers(recipe, stage, len(todo))
        if n > 1:
            log(f"note: {len(todo)} {'/'.join(stage)} steps share {n} processes")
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
