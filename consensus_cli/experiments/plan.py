"""`consensus run --plan`: what a run would do, and with ``--estimate`` how long it would take on this
machine, before any of it starts.

The plan reads the run folder as `run` does (the ledger, the workers' receipts, the saved training states)
and writes nothing. Each step is up to date, adopted from a receipt, resumed from a saved state, or run, with
the reason (never ran, recipe section changed, an input changed, an output missing or changed, or an
earlier step of this run rewrites its input).

Estimates are measured here, not looked up: a few optimizer steps of every distinct training configuration
(random weights and observations of the simulator's shapes, with the threads a worker process of the run
gets), env steps of the task with its scripted expert, and the denoising passes of each policy's experts at
batch 1. A training is its steps times the measured seconds per step; routers cost the forward passes of
their frozen experts; rollouts, collection and importance are upper bounds, every episode to the time limit
(policies that succeed end sooner: about half of it on the marker task). Each training is timed alone with
the threads a worker of its stage gets; trainings that run side by side also share caches and the memory
bus, so a parallel stage can take somewhat longer than estimated (the estimate says so). Other work on the
machine slows every timing (the estimate says so when the load is high).
Parallel stages are scheduled as the runner schedules them (workers take the steps in order), so the total
counts each group's wall time once.
"""

from __future__ import annotations

import dataclasses
import math
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import torch

from consensus_cli.errors import ConsensusError
from consensus_cli.evaluation.bench import NetSpec, build_expert, net_parameters, random_inputs, training_step_fn
from consensus_cli.experiments.pipeline import (DATA, PARALLEL_KINDS, STAGES, Ledger, Step, build_steps, report_step,
                                                training_state)
from consensus_cli.experiments.recipe import PolicySpec, Recipe, TrainSpec


@dataclass
class PlannedStep:
    id: str
    kind: str
    state: str  # up to date | adopt | resume | run | blocked (an input no step writes) | not selected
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
        elif stale_input is not None:  # its inputs change: no saved state or receipt can match them
            ps = PlannedStep(s.id, s.kind, "run", why if why == "never ran" else f"an earlier step rewrites {stale_input}")
        elif why is None:
            ps = PlannedStep(s.id, s.kind, "up to date")
        elif s.kind in PARALLEL_KINDS and ledger.receipt_for(s) is not None:
            ps = PlannedStep(s.id, s.kind, "adopt", "a worker finished it after the runner stopped")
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


def _env(recipe: Recipe, overrides: dict):
    from consensus_cli.sim import make_env

    return make_env(recipe.task, **overrides)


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


class CostModel:
    """Measured costs on this machine, each configuration timed once (``timed_steps`` after a warm-up)."""

    def __init__(self, recipe: Recipe, timed_steps: int = 3, log: Callable[[str], None] = lambda m: None,
                 data: Path | None = None):
        self.recipe, self.timed_steps, self.log, self.data = recipe, int(timed_steps), log, data
        self.shapes = _sim_shapes(recipe)
        self._experts: dict[NetSpec, torch.nn.Module] = {}
        self._cache: dict = {}

    def _expert(self, net: NetSpec):
        if net not in self._experts:
            self._experts[net] = build_expert(net, self.shapes, f"the {self.recipe.task} simulator")
        return self._experts[net]

    def _batch(self, expert, batch_size: int) -> tuple[dict, torch.Tensor]:
        return random_inputs(expert, self.shapes, batch_size)

    def _timed(self, key: tuple, threads: int, fn: Callable[[], None], what: str = "") -> "Timing":
        if key not in self._cache:
            if what:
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
            per = statistics.median(times[1:])  # the first call warms the allocator up
            self._cache[key] = Timing(per, max(0.0, times[0] - per))
        return self._cache[key]

    def valid_windows(self) -> int:
        """Validation windows of the demonstrations (a window per step of the valid split's episodes): read
        from the data when it is there to stay, else the collection's valid share at half the time limit."""
        if "valid_windows" not in self._cache:
            if self.data is not None and self.data.is_file():
                import h5py

                with h5py.File(self.data, "r") as f:
                    names = [n.decode() if isinstance(n, bytes) else str(n) for n in f["mask/valid"][()]]
                    self._cache["valid_windows"] = int(sum(f["data"][n]["actions"].shape[0] for n in names))
            else:
                c = self.recipe.collect
                self._cache["valid_windows"] = max(1, round(c.valid_fraction * c.episodes)) * self.env(c.env).max_steps // 2
        return self._cache["valid_windows"]

    def startup(self) -> float:
        """Seconds for a new worker process to start and import what a training or rollout imports."""
        if "startup" not in self._cache:
            self.log("timing a worker's start-up ...")
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", "import torch, pybullet, consensus_cli.evaluation.rollout, "
                            "consensus_cli.training.train_expert"], check=False, capture_output=True)
            self._cache["startup"] = time.perf_counter() - t0
        return self._cache["startup"]

    def train_step(self, net: NetSpec, batch_size: int, noise_draws: int, threads: int) -> "Timing":
        """Seconds of one optimizer step (loss, backward, clipping, AdamW) of an expert training."""
        expert = self._expert(net)
        obs, act = self._batch(expert, batch_size)
        step = training_step_fn(expert, obs, act, noise_draws)

        what = (f"a training step of {net.modality} ({net.size}, K={net.K}, batch {batch_size}, {noise_draws} "
                f"draw{'s' if noise_draws > 1 else ''}, {threads} thread{'s' if threads > 1 else ''})")
        return self._timed(("train", net, batch_size, noise_draws, threads), threads, step, what)

    def forward(self, net: NetSpec, batch_size: int, threads: int) -> "Timing":
        """Seconds of a no-gradient loss of a frozen expert (what a router step asks of each expert)."""
        expert = self._expert(net)
        obs, act = self._batch(expert, batch_size)
        gen = torch.Generator().manual_seed(0)

        def fwd():
            expert.eval()
            with torch.no_grad():
                expert.loss(obs, act, gen)

        return self._timed(("forward", net, batch_size, threads), threads, fwd,
                           f"a frozen {net.modality} expert's forward pass (batch {batch_size})")

    def chunk(self, nets: Sequence[NetSpec], sampler_steps: int) -> "Timing":
        """One action chunk at batch 1 (one thread, as a rollout worker): every expert encodes its observation
        once and runs its sub-policies at each denoising step."""
        total = Timing(0.0, 0.0)
        for net in nets:
            expert = self._expert(net)
            obs, _ = self._batch(expert, 1)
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

    def env(self, overrides: dict) -> "EnvCost":
        """The task's env costs with these overrides (the stepping itself is timed once, without them)."""
        if "env_bench" not in self._cache:
            from consensus_cli.sim.bench import benchmark_env

            self.log("timing env steps ...")
            self._cache["env_bench"] = benchmark_env(steps=40, task=self.recipe.task)
        key = ("env", tuple(sorted((k, repr(v)) for k, v in overrides.items())))
        if key not in self._cache:
            b = self._cache["env_bench"]
            t0 = time.perf_counter()
            env = _env(self.recipe, overrides)
            env.reset(seed=0)
            create = time.perf_counter() - t0
            self._cache[key] = EnvCost(b["ms_per_step"] / 1000.0, b["ms_per_reset"] / 1000.0, int(env.max_steps), create)
            env.close()
        return self._cache[key]


@dataclass(frozen=True)
class Timing:
    """A timed call: seconds per call once warm, and what the first call costs beyond that (once per process)."""

    per: float
    warm: float

    def __add__(self, other: "Timing") -> "Timing":
        return Timing(self.per + other.per, self.warm + other.warm)


@dataclass(frozen=True)
class EnvCost:
    step_s: float  # one control step with every sensor
    reset_s: float  # one reset of a built env
    max_steps: int  # control steps to the time limit
    create_s: float  # building the env and its first reset


def policy_nets(recipe: Recipe, p: PolicySpec) -> list[NetSpec]:
    """The expert networks a policy runs at every denoising step."""
    if p.kind == "expert":
        return [net_of_train(recipe.trained(p.expert), recipe)]
    if p.kind in ("manual", "router"):
        return [net_of_train(recipe.trained(e), recipe) for e in p.experts + ([p.prior] if p.prior else [])]
    if p.init:
        return [net_of_train(recipe.trained(e), recipe) for e in p.init]
    return [NetSpec(m, p.K, p.size, "none", "modality", tuple(p.state_fields)) for m in p.modalities]


VALIDATIONS = 6  # the trainer validates before the first step and after every fifth of the run


def _training(cost: CostModel, nets: Sequence[NetSpec], batch_size: int, noise_draws: int, steps: int,
              threads: int, frozen: bool) -> float:
    """A training's seconds: its first (warm-up) step, the rest at the measured rate, and its validations.
    ``frozen``: the networks only run forward (a router over frozen experts)."""
    from consensus_cli.training.trainer import TrainConfig

    step = Timing(0.0, 0.0)
    forward = Timing(0.0, 0.0)
    for n in nets:
        forward += cost.forward(n, batch_size, threads)
        step += cost.forward(n, batch_size, threads) if frozen else cost.train_step(n, batch_size, noise_draws, threads)
    windows = min(TrainConfig().val_max_samples, cost.valid_windows())
    val = VALIDATIONS * math.ceil(windows / batch_size) * forward.per
    return (step.warm if steps > 0 else 0.0) + step.per * steps + val


def step_seconds(cost: CostModel, recipe: Recipe, step: Step, done_steps: int, threads: int,
                 parallel: bool = False) -> tuple[float, bool]:
    """(estimated seconds, whether it is an upper bound) of one step; ``parallel``: it runs in a worker
    process of a parallel stage, which starts anew."""
    kw = step.kwargs
    start = cost.startup() if parallel else 0.0
    if step.kind == "train":
        t = kw["spec"]
        return start + _training(cost, [net_of_train(t, recipe)], t.batch_size, t.noise_draws,
                                 max(0, t.steps - done_steps), threads, frozen=False), False
    if step.kind in ("router", "joint"):
        p = kw["spec"]
        return start + _training(cost, policy_nets(recipe, p), p.batch_size, p.noise_draws,
                                 max(0, p.steps - done_steps), threads, frozen=step.kind == "router"), False
    if step.kind in ("eval", "robust"):
        ev = recipe.evaluate
        env = cost.env(kw["env"])
        nets = policy_nets(recipe, recipe.policy(kw["name"]))
        chunk = cost.chunk(nets, ev.sampler_steps)
        episode = env.reset_s + env.max_steps * env.step_s + math.ceil(env.max_steps / ev.n_action_steps) * chunk.per
        serial = any(str(s).split(":")[0] == "reposition" for s in kw["perturbations"])
        workers = 1 if serial else max(1, min(kw["workers"], kw["episodes"]))
        spawn = cost.startup() if workers > 1 else 0.0
        return spawn + chunk.warm + env.create_s + math.ceil(kw["episodes"] / workers) * episode, True
    if step.kind == "collect":
        c = kw["spec"]
        env = cost.env(c.env)
        tries = c.episodes / 0.9  # a few scripted seeds fail and are replaced
        spawn = cost.startup() if c.workers > 1 else 0.0
        episode = env.reset_s + env.max_steps * env.step_s
        return spawn + env.create_s + math.ceil(tries / max(1, c.workers)) * episode, True
    if step.kind == "importance":
        imp = recipe.importance
        env = cost.env({})
        max_steps = min(env.max_steps, imp.max_steps) if imp.max_steps else env.max_steps
        p = recipe.policy(imp.policy)
        nets = policy_nets(recipe, p)
        chunk = cost.chunk(nets, recipe.evaluate.sampler_steps)
        per_step = (env.step_s + chunk.per / recipe.evaluate.n_action_steps
                    + (1 + len(nets) * imp.draws) * chunk.per / imp.stride)
        return env.create_s + chunk.warm + imp.episodes * (env.reset_s + max_steps * per_step), True
    return 0.0, False  # compose, report: seconds at most


def _makespan(durations: Sequence[float], workers: int) -> float:
    """Wall time of jobs taken in order by the first free of `workers` workers."""
    free = [0.0] * max(1, workers)
    for d in durations:
        i = free.index(min(free))
        free[i] += d
    return max(free)


def busy_note() -> str:
    """A warning when other work holds the cores, which slows every timing down (empty when idle)."""
    cores = os.cpu_count() or 1
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    if load < 0.5 * cores:
        return ""
    return (f"the machine is busy (load {load:.1f} on {cores} cores): the timings, and so the estimates, come out "
            "slower than on an idle machine")


def estimate_plan(recipe: Recipe, planned: list[PlannedStep], steps: list[Step], out: str | os.PathLike, *,
                  log: Callable[[str], None] = lambda m: None, timed_steps: int = 3) -> float:
    """Fill in each step's estimate; returns the estimated wall time of the whole run in seconds."""
    if note := busy_note():
        log(f"note: {note}")
    collect = next(ps for ps in planned if ps.kind == "collect")
    data = None if collect.state == "run" else Path(out) / DATA  # demonstrations that stay as they are
    cost = CostModel(recipe, timed_steps=timed_steps, log=log, data=data)
    by_id = {s.id: s for s in steps}
    cores = os.cpu_count() or 1
    total = 0.0
    for stage in STAGES:
        todo = [(ps, by_id[ps.id]) for ps in planned if ps.kind in stage and ps.state in ("run", "resume")]
        todo.sort(key=lambda x: stage.index(x[0].kind))  # the runner's order within a stage
        parallel = set(stage) <= set(PARALLEL_KINDS) and recipe.workers >= 2 and len(todo) >= 2
        n = min(recipe.workers, len(todo)) if parallel else 1
        threads = max(1, cores // n) if parallel else torch.get_num_threads()
        for ps, s in todo:
            ps.seconds, ps.upper_bound = step_seconds(cost, recipe, s, ps.done_steps, threads, parallel)
        if n > 1:
            log(f"note: {len(todo)} {'/'.join(stage)} steps share {n} processes; timed one at a time, so side by "
                "side (sharing caches and the memory bus) they can take longer than estimated")
        secs = [ps.seconds for ps, _ in todo]
        total += _makespan(secs, n) if parallel else sum(secs)
    for ps in planned:
        if ps.kind in ("compose", "report") and ps.state == "run":
            ps.seconds = 0.0
    return total


def format_seconds(s: float | None, upper_bound: bool = False) -> str:
    if s is None:
        return ""
    text = f"{s:.0f} s" if s < 90 else (f"{s / 60:.1f} min" if s < 5400 else f"{s / 3600:.2f} h")
    return text + (" (limit)" if upper_bound else "")

