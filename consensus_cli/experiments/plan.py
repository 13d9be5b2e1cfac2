"""`consensus run --plan`: what a run would do, and with ``--estimate`` how long it would take on this
machine, before any of it starts.

The plan reads the run folder as `run` does (the ledger, the saved training states) and writes nothing.
Each step is up to date, resumed from a saved state, or run, with the reason (never ran, recipe section
changed, an input changed, an output missing or changed, or an earlier step of this run rewrites its input).

Estimates are measured here, not looked up: a few optimizer steps of every distinct training configuration
(random weights and observations of the simulator's shapes, with the threads a worker of its stage gets),
env steps of the task with its scripted expert, and the denoising passes of each policy's experts at batch 1.
A training is its steps times the measured seconds per step plus its validations; routers cost the forward
passes of their frozen experts; rollouts, collection and importance are upper bounds, every episode to the
time limit (policies that succeed end sooner). Trainings side by side share caches and the memory bus, and
other work on the machine slows every timing: the estimate says so. Parallel stages are scheduled as the
runner schedules them (workers take the steps in order), so the total counts each group's wall time once.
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
from consensus_cli.experiments.pipeline import PARALLEL_KINDS, STAGES, Ledger, Step, build_steps, report_step, training_state
from consensus_cli.experiments.recipe import PolicySpec, Recipe, TrainSpec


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
    """The step a training would resume from: the saved state's step when its key file shows it was left by
    this very step (what the runner checks before resuming), else None."""
    from consensus_cli.policy.checkpoint import TRAIN_STATE_KIND, read_meta

    key_file = Path(str(state) + ".key")
    if not (state.is_file() and key_file.is_file() and key_file.read_text() == run_key):
        return None
    try:
        return int(read_meta(state, TRAIN_STATE_KIND, "training state").get("step", 0))
    except (ConsensusError, TypeError, ValueError):
        return None


def plan_recipe(recipe: Recipe, out: str | os.PathLike, *, only: Sequence[str] = (),
                force: bool = False) -> tuple[list[PlannedStep], list[Step]]:
    """What `consensus run` would do with each step now, and why; reads the run folder, writes nothing."""
    from consensus_cli.experiments.pipeline import _selected, check_only

    out = Path(out)
    steps = build_steps(recipe)
    check_only(steps, only)
    ledger = Ledger(out, recipe)
    rewritten: set[str] = set()  # outputs that this run writes anew
    planned: list[PlannedStep] = []
    for s in steps + [report_step(recipe, ledger, steps)]:
        stale_input = next((i for i in s.inputs if i in rewritten), None)
        why = ledger.why_stale(s)
        if not _selected(s, only):
            ps = PlannedStep(s.id, s.kind, "not selected")
        elif force:
            ps = PlannedStep(s.id, s.kind, "run", "--force")
        elif stale_input is not None:  # its inputs change: no saved state can match them
            ps = PlannedStep(s.id, s.kind, "run", why if why == "never ran" else f"an earlier step rewrites {stale_input}")
        elif why is None:
            ps = PlannedStep(s.id, s.kind, "up to date")
        else:
            ps = PlannedStep(s.id, s.kind, "run", why)
            spec = s.kwargs.get("spec")
            state = training_state(out, s.kind, spec.name) if s.kind in ("train", "joint") else None
            done = saved_step(state, ledger.run_key(s)) if state is not None else None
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


# --- cost model ---------------------------------------------------------------------------------------
def _sim_shapes(recipe: Recipe) -> dict[str, tuple]:
    """{observation key: per-step shape} as the recipe's task records them."""
    from consensus_cli.sim.registry import task_configs

    return task_configs(recipe.task, **recipe.collect.env)[1].observation_shapes()


def net_of_train(t: TrainSpec, recipe: Recipe) -> NetSpec:
    """What a [[train]] entry's network costs depend on; a matched baseline (match_params) with its widths
    scaled to the named entries' parameters, as train_expert scales them."""
    net = NetSpec(t.modality, t.K, t.size, t.fusion, t.views, tuple(t.state_fields))
    if t.match_params:
        shapes = _sim_shapes(recipe)
        where = f"the {recipe.task} simulator"
        target = sum(net_parameters(net_of_train(recipe.trained(n), recipe), shapes, where) for n in t.match_params)
        net = dataclasses.replace(net, parameters=target)
    return net


def policy_nets(recipe: Recipe, p: PolicySpec) -> list[NetSpec]:
    """The expert networks a policy runs at every denoising step."""
    if p.kind == "expert":
        return [net_of_train(recipe.trained(p.expert), recipe)]
    names = p.experts + ([p.prior] if p.prior else []) if p.kind in ("manual", "router") else p.init
    if names:
        return [net_of_train(recipe.trained(e), recipe) for e in names]
    return [NetSpec(m, p.K, p.size, "none", "modality", tuple(p.state_fields)) for m in p.modalities]


class CostModel:
    """Measured seconds per call on this machine, each configuration timed once (median of ``timed_steps``
    calls after a warm-up call)."""

    def __init__(self, recipe: Recipe, timed_steps: int = 3, log: Callable[[str], None] = lambda m: None):
        self.recipe, self.timed_steps, self.log = recipe, int(timed_steps), log
        self.shapes = _sim_shapes(recipe)
        self._experts: dict[NetSpec, torch.nn.Module] = {}
        self._cache: dict = {}

    def _inputs(self, net: NetSpec, batch_size: int):
        if net not in self._experts:
            self._experts[net] = build_expert(net, self.shapes, f"the {self.recipe.task} simulator")
        expert = self._experts[net]
        return (expert, *random_inputs(expert, self.shapes, batch_size))

    def _timed(self, key: tuple, threads: int, fn: Callable[[], None], what: str) -> float:
        if key not in self._cache:
            self.log(f"timing {what} ...")
            before = torch.get_num_threads()
            torch.set_num_threads(max(1, threads))
            try:
                times = []
                for _ in range(self.timed_steps + 1):
                    t0 = time.perf_counter()
                    fn()
                    times.append(time.perf_counter() - t0)
            finally:
                torch.set_num_threads(before)
            self._cache[key] = statistics.median(times[1:])  # the first call warms the allocator up
        return self._cache[key]

    def train_step(self, net: NetSpec, batch_size: int, noise_draws: int, threads: int) -> float:
        """One optimizer step (loss, backward, clipping, AdamW) of an expert training."""
        expert, obs, act = self._inputs(net, batch_size)
        return self._timed(("train", net, batch_size, noise_draws, threads), threads,
                           training_step_fn(expert, obs, act, noise_draws),
                           f"a training step of {net.modality} ({net.size}, K={net.K}, batch {batch_size}, "
                           f"{noise_draws} draw(s), {threads} thread(s))")

    def forward(self, net: NetSpec, batch_size: int, threads: int) -> float:
        """A no-gradient loss of a frozen expert (what a router step or a validation batch asks of it)."""
        expert, obs, act = self._inputs(net, batch_size)
        gen = torch.Generator().manual_seed(0)

        def fwd():
            expert.eval()
            with torch.no_grad():
                expert.loss(obs, act, gen)

        return self._timed(("forward", net, batch_size, threads), threads, fwd,
                           f"a frozen {net.modality} expert's forward pass (batch {batch_size})")

    def chunk(self, nets: Sequence[NetSpec], sampler_steps: int) -> float:
        """One action chunk at batch 1 (one thread, as a rollout worker): every expert encodes its observation
        once and runs its sub-policies at each denoising step."""
        total = 0.0
        for net in nets:
            expert, obs, _ = self._inputs(net, 1)
            a = torch.zeros(1, expert.cfg.horizon, expert.cfg.action_dim)
            k = torch.zeros(1, dtype=torch.long)

            def one(expert=expert, obs=obs, a=a, k=k):
                expert.eval()
                with torch.no_grad():
                    conds = expert.conditions(expert.normalize_obs(obs))
                    for _ in range(sampler_steps):
                        expert.eps(a, k, conds)

            total += self._timed(("chunk", net, sampler_steps), 1, one,
                                 f"a {net.modality} expert's chunk ({sampler_steps} denoising steps)")
        return total

    def episode_env_s(self, overrides: dict) -> tuple[float, int]:
        """(seconds of an episode's env to the time limit with these overrides, its control steps); the
        stepping itself is timed once, without them."""
        from consensus_cli.sim import make_env
        from consensus_cli.sim.bench import benchmark_env

        if "env_bench" not in self._cache:
            self.log("timing env steps ...")
            self._cache["env_bench"] = benchmark_env(steps=40, task=self.recipe.task)
        b = self._cache["env_bench"]
        env = make_env(self.recipe.task, **overrides)
        steps = int(env.max_steps)
        env.close()
        return (b["ms_per_reset"] + steps * b["ms_per_step"]) / 1000.0, steps


VALIDATIONS = 6  # the trainer validates before the first step and after every fifth of the run


def _training(cost: CostModel, nets: Sequence[NetSpec], batch_size: int, noise_draws: int, steps: int,
              threads: int, frozen: bool) -> float:
    """A training's seconds: its steps at the measured rate and its validations (at most val_max_samples
    windows each). ``frozen``: the networks only run forward (a router over frozen experts)."""
    from consensus_cli.training.trainer import TrainConfig

    forward = sum(cost.forward(n, batch_size, threads) for n in nets)
    step = forward if frozen else sum(cost.train_step(n, batch_size, noise_draws, threads) for n in nets)
    return step * steps + VALIDATIONS * math.ceil(TrainConfig().val_max_samples / batch_size) * forward


def step_seconds(cost: CostModel, recipe: Recipe, step: Step, done_steps: int, threads: int) -> tuple[float, bool]:
    """(estimated seconds, whether it is an upper bound) of one step."""
    kw = step.kwargs
    if step.kind == "train":
        t = kw["spec"]
        return _training(cost, [net_of_train(t, recipe)], t.batch_size, t.noise_draws,
                         max(0, t.steps - done_steps), threads, frozen=False), False
    if step.kind in ("router", "joint"):
        p = kw["spec"]
        return _training(cost, policy_nets(recipe, p), p.batch_size, p.noise_draws,
                         max(0, p.steps - done_steps), threads, frozen=step.kind == "router"), False
    ev = recipe.evaluate
    if step.kind in ("eval", "robust"):
        env_s, max_steps = cost.episode_env_s(kw["env"])
        chunk = cost.chunk(policy_nets(recipe, recipe.policy(kw["name"])), ev.sampler_steps)
        episode = env_s + math.ceil(max_steps / ev.n_action_steps) * chunk
        serial = any(str(s).split(":")[0] == "reposition" for s in kw["perturbations"])
        workers = 1 if serial else max(1, min(kw["workers"], kw["episodes"]))
        return math.ceil(kw["episodes"] / workers) * episode, True
    if step.kind == "collect":
        c = kw["spec"]
        env_s, _ = cost.episode_env_s(c.env)
        return math.ceil(c.episodes / 0.9 / max(1, c.workers)) * env_s, True  # a few scripted seeds fail: replaced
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
        i = free.index(min(free))
        free[i] += d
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
        todo = [(ps, by_id[ps.id]) for ps in planned if ps.kind in stage and ps.state in ("run", "resume")]
        todo.sort(key=lambda x: stage.index(x[0].kind))  # the runner's order within a stage
        parallel = set(stage) <= set(PARALLEL_KINDS) and recipe.workers >= 2 and len(todo) >= 2
        n = min(recipe.workers, len(todo)) if parallel else 1
        threads = max(1, cores // n) if parallel else torch.get_num_threads()
        for ps, s in todo:
            ps.seconds, ps.upper_bound = step_seconds(cost, recipe, s, ps.done_steps, threads)
        if n > 1:
            log(f"note: {len(todo)} {'/'.join(stage)} steps share {n} processes; timed one at a time, so side by "
                "side (sharing caches and the memory bus) they can take longer than estimated")
        total += _makespan([ps.seconds for ps, _ in todo], n)
    for ps in planned:
        if ps.kind in ("compose", "report") and ps.state == "run":
            ps.seconds = 0.0
    return total


def format_seconds(s: float | None, upper_bound: bool = False) -> str:
    if s is None:
        return ""
    text = f"{s:.0f} s" if s < 90 else (f"{s / 60:.1f} min" if s < 5400 else f"{s / 3600:.2f} h")
    return text + (" (limit)" if upper_bound else "")
