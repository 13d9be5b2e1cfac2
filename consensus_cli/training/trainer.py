"""One training loop for every model in the toolkit (expert, router, joint): AdamW, cosine schedule
with linear warm-up, an EMA of the weights, validation on mask/valid, a rich progress bar, and
resumable state saved as safetensors (never pickled).

Devices: `device` is resolved by consensus_cli/devices.py (auto, cpu, cuda[:N], mps); `precision` bf16 / fp16 runs
the forward pass under torch.autocast on a GPU (fp16 with a torch.amp.GradScaler). On the CPU batches are
gathered on a helper thread, as always (a CPU run is byte-identical to one before devices existed); on a GPU a
torch.utils.data.DataLoader gathers them in worker processes into pinned memory (`loader_workers`).

Data parallel: under torchrun with WORLD_SIZE > 1 (training/distributed.py) every rank draws the same global
batch and trains on its rows of it, inside DistributedDataParallel; the loss is weighted so that the averaged
gradient is the one-process gradient; rank 0 alone writes the resumable state.

EMA decay (Diffusion Policy's schedule): decay_t = min(1 - (1 + t)^(-power), max_decay).
"""

from __future__ import annotations

import copy
import math
import os
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from torch import Tensor, nn

from consensus_cli.data.sampler import WindowSampler
from consensus_cli.devices import resolve_precision
from consensus_cli.errors import ConsensusError
from consensus_cli.policy.checkpoint import TRAIN_STATE_KIND, load_tensors, save_tensors
from consensus_cli.policy.expert import to_tensors
from consensus_cli.schema import check_number
from consensus_cli.training import distributed as ddp
from consensus_cli.training.curves import RunLog

LossFn = Callable[[nn.Module, dict, torch.Generator], tuple[Tensor, dict]]


MAX_SEED = 2**62  # seeds (and seed + step, drawn for resumed streams) stay inside torch's 64-bit generators
MAX_STEPS = 10_000_000  # optimizer steps of one training
MAX_BATCH = 65_536
MAX_NOISE_DRAWS = 64  # (noise, k) draws per window: each multiplies a step's U-Net batch


@dataclass
class TrainConfig:
    steps: int | None = None  # total optimizer steps (wins over epochs)
    epochs: int | None = None  # passes over the training windows
    batch_size: int = 64
    lr: float = 3e-4  # the paper's code uses 1e-4 with far longer runs
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    warmup_steps: int = 500  # capped at a tenth of the run
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    seed: int = 0
    device: str = "cpu"  # auto, cpu, cuda, cuda:N, mps (resolved by check())
    precision: str = "fp32"  # fp32, or on a GPU bf16 / fp16 autocast
    loader_workers: int | None = None  # DataLoader worker processes; None: on a GPU a few, on the CPU none (thread)
    val_every: int = 0  # steps between validations (0: five times per run)
    val_max_samples: int = 256
    grad_clip: float = 1.0
    stop_after: int | None = None  # stop after this many steps in this invocation; continue later with resume
    noise_draws: int = 1  # expert training: (noise, k) draws per window, the observation encoded once

    def total_steps(self, n_samples: int) -> int:
        if self.steps is not None:
            if self.steps < 1:
                raise ConsensusError(f"steps must be >= 1, got {self.steps}")
            return self.steps
        epochs = 10 if self.epochs is None else self.epochs
        if epochs < 1:
            raise ConsensusError(f"epochs must be >= 1, got {epochs}")
        return epochs * math.ceil(n_samples / self.batch_size)

    def check(self, name: Callable[[str], str] = str) -> None:
        """Every number a finite value in its range (one line naming the option, as ``name`` spells it: the CLI
        passes its flags), then the device."""
        if self.steps is not None:
            check_number(self.steps, name("steps"), low=1, high=MAX_STEPS, integer=True)
        if self.epochs is not None:
            check_number(self.epochs, name("epochs"), low=1, integer=True)
        check_number(self.batch_size, name("batch_size"), low=1, high=MAX_BATCH, integer=True)
        check_number(self.lr, name("lr"), low=0, high=1, low_open=True, hint="e.g. 3e-4")
        check_number(self.seed, name("seed"), low=0, high=MAX_SEED, integer=True)
        check_number(self.noise_draws, name("noise_draws"), low=1, high=MAX_NOISE_DRAWS, integer=True)
        check_number(self.weight_decay, name("weight_decay"), low=0)
        if not isinstance(self.betas, (tuple, list)) or len(self.betas) != 2:
            raise ConsensusError(f"{name('betas')} must be two numbers in [0, 1), got {self.betas!r}")
        for b in self.betas:
            check_number(b, name("betas"), low=0, high=1, high_open=True)
        check_number(self.warmup_steps, name("warmup_steps"), low=0, integer=True)
        check_number(self.ema_power, name("ema_power"), low=0, low_open=True)
        check_number(self.ema_max_decay, name("ema_max_decay"), low=0, high=1)
        check_number(self.val_every, name("val_every"), low=0, integer=True)
        check_number(self.val_max_samples, name("val_max_samples"), low=1, integer=True)
        check_number(self.grad_clip, name("grad_clip"), low=0)
        if self.stop_after is not None:
            check_number(self.stop_after, name("stop_after"), low=1, integer=True)
        if self.loader_workers is not None and self.loader_workers < 0:
            raise ConsensusError(f"{name('loader_workers')} must be >= 0, got {self.loader_workers}")
        self.device = ddp.rank_device(self.device)  # 'auto' -> 'cpu' or 'cuda:0' (under torchrun: cuda:LOCAL_RANK)
        resolve_precision(self.precision, self.device)


@dataclass
class TrainResult:
    steps: int
    train_loss: float
    val_loss: float | None
    history: list[dict] = field(default_factory=list)
    samples_per_s: float = 0.0
    extra: dict = field(default_factory=dict)  # what a caller measured after the run (e.g. router weight spread)


def seeded_init(seed: int, build: Callable[[], nn.Module]) -> nn.Module:
    """Build a model with its initial weights drawn from `seed`, leaving torch's global RNG as it was."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build()


class EMA:
    """Exponential moving average of a model's parameters and buffers."""

    def __init__(self, model: nn.Module, power: float, max_decay: float):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_decay, self.step = power, max_decay, 0

    def decay(self) -> float:
        return min(max(1 - (1 + self.step) ** -self.power, 0.0), self.max_decay)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay()
        ema_p, p = list(self.model.parameters()), [q.detach() for q in model.parameters()]
        torch._foreach_mul_(ema_p, d)
        torch._foreach_add_(ema_p, p, alpha=1 - d)  # theta_ema = d theta_ema + (1 - d) theta
        for be, b in zip(self.model.buffers(), model.buffers()):
            be.copy_(b)
        self.step += 1


def lr_lambda(warmup: int, total: int) -> Callable[[int], float]:
    """Linear warm-up to the base rate, then cosine decay to zero."""
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, total - warmup))))
    return f


def _flat_optimizer_state(opt: torch.optim.Optimizer, params: list[Tensor]) -> dict[str, Tensor]:
    out = {}
    for i, p in enumerate(params):
        for name, v in opt.state.get(p, {}).items():
            out[f"opt.{i}.{name}"] = v if torch.is_tensor(v) else torch.tensor(v)
    return out


def _to_param(p: Tensor, name: str, v: Tensor) -> Tensor:
    """A saved optimizer tensor as torch's Optimizer.load_state_dict places it: the moments on the parameter's
    device and dtype; AdamW's `step` stays a CPU float (what the non-capturable foreach path expects)."""
    if name == "step":
        return v.to(torch.float32)
    return v.to(device=p.device, dtype=p.dtype) if v.is_floating_point() else v.to(p.device)


def _load_optimizer_state(opt: torch.optim.Optimizer, params: list[Tensor], tensors: dict[str, Tensor]) -> None:
    for i, p in enumerate(params):
        st = {name.split(".", 2)[2]: v for name, v in tensors.items() if name.startswith(f"opt.{i}.")}
        if st:
            opt.state[p] = {name: _to_param(p, name, v) for name, v in st.items()}


@dataclass(frozen=True)
class Shard:
    """Under data parallelism: this rank's rows [start, stop) of a global batch of `size` windows."""
    start: int
    stop: int
    size: int

    @property
    def window_rows(self) -> tuple[int, int, int]:
        """(start, stop, size): what augmentation and random crops draw for (data/augment.py, drawing_rows)."""
        return self.start, self.stop, self.size

    def rows(self, draws: int, device) -> Tensor:
        """Indices of this rank's rows among the draws * size rows of draws stacked draw after draw."""
        return torch.cat([torch.arange(d * self.size + self.start, d * self.size + self.stop, device=device)
                          for d in range(draws)])


def training_draws(schedule, a0: Tensor, gen: torch.Generator, draws: int = 1, shard: Shard | None = None):
    """(noise, k, a^k) as schedule.training_draws; with a shard, the draws of the whole global batch are made
    (same generator, same order as one process) and this rank keeps its rows of them."""
    if shard is None:
        return schedule.training_draws(a0, gen, draws)
    noise, k, _ = schedule.training_draws(a0.new_zeros((shard.size, *a0.shape[1:])), gen, draws)
    rows = shard.rows(draws, noise.device)
    noise, k = noise[rows], k[rows]
    return noise, k, schedule.add_noise(a0.repeat(draws, *([1] * (a0.dim() - 1))), noise, k)


class _LossModule(nn.Module):
    """The model and its loss as one module, so that DistributedDataParallel's forward sees the loss computed."""

    def __init__(self, model: nn.Module, loss_fn: LossFn):
        super().__init__()
        self.model, self.loss_fn = model, loss_fn

    def forward(self, batch: dict, gen: torch.Generator):
        return self.loss_fn(self.model, batch, gen)




class _Batches(torch.utils.data.Dataset):
    """DataLoader items: (step, rows) -> (step, batch as CPU tensors), gathered in a worker process."""

    def __init__(self, sampler: WindowSampler):
        self.sampler = sampler

    def __getitem__(self, item):
        step, rows = item
        b = self.sampler.batch(rows)
        return step, {"obs": {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in b["obs"].items()},
                      "action": torch.from_numpy(np.ascontiguousarray(b["action"]))}


def nonfinite_tensors(named) -> list[str]:
    """Names of the floating-point tensors among (name, tensor) pairs that hold NaN or inf."""
    floats = [(n, t) for n, t in named if torch.is_tensor(t) and t.is_floating_point()]
    return [n for n, t in floats if not bool(torch.isfinite(t).all())]


def check_finite(model: nn.Module, what: str, path) -> None:
    """Refuse to write a model with NaN or inf in its weights (the file at `path` stays as it was)."""
    bad = nonfinite_tensors(model.state_dict().items())
    if bad:
        raise ConsensusError(f"{what} has NaN or inf in {len(bad)} weight tensors (e.g. {bad[0]}): training "
                             f"diverged; nothing was written to '{path}'; lower the learning rate (lr) or check the data")


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during a training that saved its resumable state first (the CLI prints where, and exits 130)."""

    def __init__(self, step: int, total: int, state_path: Path, main: bool = True):
        super().__init__(f"interrupted at step {step} of {total}: saved the training state to '{state_path}'")
        self.step, self.total, self.state_path, self.main = step, total, state_path, main


class _StopRequest:
    """While entered (in the main thread, where Ctrl-C is not ignored): the first SIGINT asks the loop to stop after
    its step; a second one raises KeyboardInterrupt at once, as Ctrl-C does without it."""

    def __init__(self, enabled: bool = True):
        self.enabled, self.requested, self._previous = enabled, False, None

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self):
        if self.enabled and threading.current_thread() is threading.main_thread():
            previous = signal.getsignal(signal.SIGINT)
            if previous is not signal.SIG_IGN:  # a shell's background job ignores Ctrl-C: so do we
                self._previous = previous
                signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
        return False


class Trainer:
    def __init__(self, model: nn.Module, loss_fn: LossFn, train: WindowSampler, valid: WindowSampler | None,
                 cfg: TrainConfig, label: str = "train", console: Console | None = None, show_progress: bool = True):
        cfg.check()
        self.model, self.loss_fn, self.train, self.valid, self.cfg = model, loss_fn, train, valid, cfg
        self.device = torch.device(cfg.device)
        self.precision = resolve_precision(cfg.precision, self.device)
        self.label, self.console, self.show_progress = label, console or Console(stderr=True), show_progress
        self.params = [p for p in model.parameters() if p.requires_grad]
        if not self.params:
            raise ConsensusError("nothing to train: the model has no trainable parameters")

    def _batch(self, b: dict) -> dict:
        return {"obs": to_tensors(b["obs"], self.cfg.device), "action": torch.from_numpy(b["action"]).to(self.cfg.device)}

    def _loader_workers(self, world: ddp.World) -> int:
        if self.cfg.loader_workers is not None:
            return self.cfg.loader_workers
        if self.device.type == "cpu":
            return 0  # the helper thread: CPU runs keep their batches and their bytes
        local = int(os.environ.get("LOCAL_WORLD_SIZE", world.size if world.distributed else 1))
        return max(1, min(4, (os.cpu_count() or 2) // max(1, local) - 1))

    @torch.no_grad()
    def validate(self, model: nn.Module) -> float | None:
        if self.valid is None or len(self.valid) == 0:
            return None
        was = model.training
        model.eval()
        gen = torch.Generator(device=self.cfg.device).manual_seed(12345)  # same noise every validation
        n = min(len(self.valid), self.cfg.val_max_samples)
        idx = np.linspace(0, len(self.valid) - 1, n).astype(int)
        total, count = 0.0, 0
        for i in range(0, n, self.cfg.batch_size):
            b = self._batch(self.valid.batch(idx[i:i + self.cfg.batch_size]))
            with self.precision.autocast():
                loss, _ = self.loss_fn(model, b, gen)
            total += float(loss) * len(idx[i:i + self.cfg.batch_size])
            count += len(idx[i:i + self.cfg.batch_size])
        model.train(was)
        return total / count

    def fit(self, state_path: str | os.PathLike | None = None, resume: bool = False,
            log_dir: str | os.PathLike | None = None,
            curve_path: str | os.PathLike | None = None) -> tuple[nn.Module, TrainResult]:
        """Train; returns (EMA model, result). With resume, continue from state_path's saved state.

        ``log_dir``: TensorBoard event files; ``curve_path``: the loss-curve PNG (training/curves.py); rank 0 alone
        writes them. With a ``state_path``, Ctrl-C (SIGINT) finishes the step under way, saves the state there and
        raises TrainingInterrupted; a second Ctrl-C stops at once. A non-finite loss, validation loss or weight
        stops the run with a ConsensusError before anything non-finite is saved."""
        cfg = self.cfg
        world = ddp.init_from_env(cfg.device)
        total = cfg.total_steps(len(self.train))
        warmup = max(1, min(cfg.warmup_steps, total // 10))
        # random crops and augmentation draw from torch's RNG: every rank draws them for the whole global batch
        # (Augmentation.apply's rows, drawing_rows) from the same stream, as one process does, and keeps its rows
        torch.manual_seed(cfg.seed)
        rng = np.random.default_rng(cfg.seed)  # the same on every rank: every rank draws the same global batch
        gen = torch.Generator(device=cfg.device).manual_seed(cfg.seed + 1)  # noise draws, made for the global batch
        self.model.to(cfg.device).train()
        opt = torch.optim.AdamW(self.params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay, foreach=True)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(warmup, total))
        ema = EMA(self.model, cfg.ema_power, cfg.ema_max_decay)
        scaler = self.precision.grad_scaler()
        start, history = 0, []
        if resume:
            start, history = self._restore(state_path, opt, sched, ema, rng, gen, scaler, world)
            if start >= total:
                raise ConsensusError(f"the saved run already did {start} steps (>= {total}); ask for more steps to resume")
        if world.distributed and min(cfg.batch_size, len(self.train)) < world.size:
            raise ConsensusError(f"batch size {cfg.batch_size} is the global batch, split over {world.size} processes: "
                                 f"give at least one window per process")
        net = None
        if world.distributed:
            from torch.nn.parallel import DistributedDataParallel

            ids = [self.device.index] if self.device.type == "cuda" else None
            net = DistributedDataParallel(_LossModule(self.model, self.loss_fn), device_ids=ids)
        val_every = cfg.val_every or max(1, total // 5)
        loss_ema, train_time, seen = None, 0.0, 0
        cols = [TextColumn(f"[bold]{self.label}"), BarColumn(), MofNCompleteColumn(),
                TextColumn("loss {task.fields[loss]}"), TextColumn("val {task.fields[val]}"),
                TextColumn("{task.fields[sps]} samples/s"), TimeRemainingColumn()]
        val = None
        if not resume:
            history.append({"step": 0, "train_loss": None, "val_loss": self.validate(ema.model)})
        self._saved = (start if resume else None)  # the step of the last good state on disk
        show = self.show_progress and world.is_main
        log = RunLog(log_dir, curve_path, start, resume, self.label) if world.is_main else RunLog(None, None, 0, False, "")
        stop = _StopRequest(enabled=state_path is not None)
        diverged = lambda step, what: self._diverged(step, total, what, state_path)
        with Progress(*cols, console=self.console, disable=not show, transient=False) as prog, stop:
            task = prog.add_task(self.label, total=total, completed=start, loss="-", val="-", sps="-")
            end = total if cfg.stop_after is None else min(total, start + cfg.stop_after)
            draw = lambda: rng.choice(len(self.train), size=min(cfg.batch_size, len(self.train)), replace=False)
            batches = self._batches(start, end, draw, rng, world)
            try:
                for step in range(start, end):
                    t0 = time.perf_counter()
                    idx, rng_state, b = next(batches)
                    if net is None:
                        with self.precision.autocast():
                            loss, logs = self.loss_fn(self.model, b, gen)
                        if not torch.isfinite(loss):
                            raise diverged(step, f"loss {float(loss.detach())}")
                    else:
                        with self.precision.autocast():
                            loss, logs = net(b, gen)
                        shard = b["shard"]
                        # each rank's loss is a mean over its rows; weighted by its share, DDP's average of the
                        # gradients is the gradient of the mean over the global batch
                        loss = loss * ((shard.stop - shard.start) * world.size / shard.size)
                        # the loss and a Ctrl-C on any rank in one reduction: every rank stops at the same step
                        red = torch.stack([loss.detach().float(),
                                           torch.tensor(float(stop.requested), device=loss.device)])
                        torch.distributed.all_reduce(red)
                        mean, stopping = red[0] / world.size, bool(red[1] > 0)
                        if not torch.isfinite(mean):  # every rank sees the same value, so all stop together
                            raise diverged(step, f"loss {float(mean)}")
                    lr_now = float(opt.param_groups[0]["lr"])
                    opt.zero_grad(set_to_none=True)
                    if scaler is None:
                        loss.backward()
                        if cfg.grad_clip:
                            nn.utils.clip_grad_norm_(self.params, cfg.grad_clip)
                        opt.step()
                    else:
                        scaler.scale(loss).backward()
                        scaler.unscale_(opt)
                        if cfg.grad_clip:
                            nn.utils.clip_grad_norm_(self.params, cfg.grad_clip)
                        scaler.step(opt)  # skipped where fp16 gradients overflowed
                        scaler.update()
                    sched.step()
                    ema.update(self.model)
                    seen += len(idx)
                    train_time += time.perf_counter() - t0
                    lv = float(loss.detach()) if net is None else float(mean)
                    loss_ema = lv if loss_ema is None else 0.95 * loss_ema + 0.05 * lv
                    log.step(step + 1, lv, lr_now)
                    if (step + 1) % val_every == 0 or step + 1 in (total, end):
                        val = self.validate(ema.model)
                        if val is not None and not math.isfinite(val):
                            raise diverged(step, f"validation loss {val}")
                        history.append({"step": step + 1, "train_loss": loss_ema, "val_loss": val, **logs})
                        log.validation(step + 1, loss_ema, val)
                        if state_path is not None:
                            self._save(state_path, step + 1, opt, sched, ema, rng_state, gen, history, scaler, world,
                                       total)
                    sps = seen / max(train_time, 1e-9)
                    prog.update(task, advance=1, loss=f"{loss_ema:.4f}", val="-" if val is None else f"{val:.4f}",
                                sps=f"{sps:.0f}")
                    if (stop.requested if net is None else stopping) and step + 1 < end:
                        if self._saved != step + 1:
                            self._save(state_path, step + 1, opt, sched, ema, rng_state, gen, history, scaler, world,
                                       total)
                        raise TrainingInterrupted(step + 1, total, Path(state_path), world.is_main)
            finally:
                batches.close()
                log.close(history)
        elapsed = max(train_time, 1e-9)  # optimisation only, validation excluded
        result = TrainResult(steps=end, train_loss=float(loss_ema), val_loss=val, history=history,
                             samples_per_s=seen / elapsed)
        return ema.model, result

    def _diverged(self, step: int, total: int, what: str, state_path) -> ConsensusError:
        kept = ("" if state_path is None else
                f"; the last good training state (step {self._saved}) stays in '{state_path}'" if self._saved
                else "; nothing was saved")
        return ConsensusError(f"training diverged at step {step + 1} of {total} ({what}): lower the learning rate (lr, it is "
                              f"{self.cfg.lr:g}) or check the data{kept}")

    def _batches(self, start: int, end: int, draw: Callable[[], np.ndarray], rng: np.random.Generator, world: ddp.World):
        """(global indices, sampler state after their draw, this rank's batch on the device) for each step.

        The indices are drawn here, in step order, so the batches are those of a serial loop; the state saved
        for --resume is the generator's as it stood after that step's draw. Under data parallelism the batch
        holds this rank's rows of the global batch and their Shard."""
        if start >= end:
            return
        shard_of = lambda ix: None if not world.distributed else Shard(*world.rows(len(ix)), len(ix))
        mine = lambda ix, sh: ix if sh is None else ix[sh.start:sh.stop]
        workers = self._loader_workers(world)
        if workers == 0:
            # The next batch is gathered on a helper thread while this step runs (numpy's gather and the tensor
            # copy release the GIL).
            prefetch = ThreadPoolExecutor(1, thread_name_prefix="batch")
            gather = lambda ix, sh: self._batch(self.train.batch(mine(ix, sh)))
            try:
                nxt = draw()
                sh = shard_of(nxt)
                upcoming = (nxt, copy.deepcopy(rng.bit_generator.state), sh, prefetch.submit(gather, nxt, sh))
                for step in range(start, end):
                    idx, rng_state, sh, pending = upcoming
                    b = pending.result()
                    if step + 1 < end:
                        nxt = draw()
                        shn = shard_of(nxt)
                        upcoming = (nxt, copy.deepcopy(rng.bit_generator.state), shn, prefetch.submit(gather, nxt, shn))
                    if sh is not None:
                        b["shard"] = sh
                    yield idx, rng_state, b
            finally:
                prefetch.shutdown(wait=True, cancel_futures=True)
            return
        # GPU: worker processes gather the batches into pinned memory, a few steps ahead; the indices are still
        # drawn here (the DataLoader iterates its sampler in this process), in step order.
        drawn: dict[int, tuple] = {}

        def plan():
            for step in range(start, end):
                ix = draw()
                sh = shard_of(ix)
                drawn[step] = (ix, copy.deepcopy(rng.bit_generator.state), sh)
                yield step, mine(ix, sh)

        pin = self.device.type == "cuda"
        loader = torch.utils.data.DataLoader(_Batches(self.train), sampler=plan(), batch_size=None, num_workers=workers,
                                             pin_memory=pin, prefetch_factor=2,
                                             generator=torch.Generator().manual_seed(self.cfg.seed))  # not torch's global RNG
        it = iter(loader)
        try:
            for _ in range(start, end):
                step, cpu = next(it)
                idx, rng_state, sh = drawn.pop(step)
                b = {"obs": {k: v.to(self.device, non_blocking=pin) for k, v in cpu["obs"].items()},
                     "action": cpu["action"].to(self.device, non_blocking=pin)}
                if sh is not None:
                    b["shard"] = sh
                yield idx, rng_state, b
        finally:
            del it

    # --- resumable state ----------------------------------------------------------------------------
    def _rng_states(self) -> dict[str, Tensor]:
        out = {"torch_global": torch.get_rng_state()}
        if self.device.type == "cuda":
            out["cuda"] = torch.cuda.get_rng_state(self.device)
        return out

    def _save(self, path, step, opt, sched, ema, rng_state, gen, history, scaler=None, world=None,
              total: int | None = None) -> None:
        world = world or ddp.World()
        # never a state with NaN or inf in it: the weights are alike on every rank, so every rank stops here alike
        bad = nonfinite_tensors(list(self.model.state_dict().items()) + list(ema.model.state_dict().items())
                                + list(_flat_optimizer_state(opt, self.params).items()))
        if bad:
            raise self._diverged(step - 1, total or step, f"{len(bad)} weight tensors hold NaN or inf, e.g. {bad[0]}",
                                 path)
        per_rank = ddp.all_gather_states(self._rng_states()) if world.distributed else [self._rng_states()]
        if not world.is_main:
            self._saved = step
            return  # rank 0 alone writes; the others only gave it their RNG states
        tensors = {f"model.{k}": v for k, v in self.model.state_dict().items()}
        tensors.update({f"ema.{k}": v for k, v in ema.model.state_dict().items()})
        tensors.update(_flat_optimizer_state(opt, self.params))
        tensors["rng.torch_global"] = per_rank[0]["torch_global"]
        tensors["rng.noise"] = gen.get_state()
        if "cuda" in per_rank[0]:
            tensors["rng.cuda"] = per_rank[0]["cuda"]
        for r, st in enumerate(per_rank[1:], start=1):
            tensors.update({f"rng.rank{r}.{name}": v for name, v in st.items()})
        meta = {"step": step, "ema_step": ema.step, "sched": sched.state_dict(), "numpy_rng": rng_state,
                "history": history, "config": asdict(self.cfg)}
        if world.distributed:
            meta["world_size"] = world.size
        if self.device.type != "cpu":
            meta["noise_device"] = self.device.type  # absent: a CPU generator's state
        if scaler is not None:
            meta["grad_scaler"] = scaler.state_dict()
        save_tensors(path, tensors, TRAIN_STATE_KIND, meta)
        self._saved = step

    def _restore(self, path, opt, sched, ema, rng, gen, scaler=None, world=None):
        world = world or ddp.World()
        if path is None or not Path(path).exists():
            raise ConsensusError(f"resume: no saved training state at '{path}'; start the training without resume first")
        tensors, meta = load_tensors(path, TRAIN_STATE_KIND, "training state")
        model_sd = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
        ema_sd = {k[4:]: v for k, v in tensors.items() if k.startswith("ema.")}
        try:
            self.model.load_state_dict(model_sd)
            ema.model.load_state_dict(ema_sd)
        except RuntimeError:
            raise ConsensusError(f"resume: the state in '{path}' is for a different model; train from scratch") from None
        _load_optimizer_state(opt, self.params, tensors)
        sched.load_state_dict(meta["sched"])
        for group, lr in zip(opt.param_groups, sched.get_last_lr()):
            group["lr"] = lr  # the optimizer resumes at the scheduled rate, not the initial one
        ema.step = int(meta["ema_step"])
        rng.bit_generator.state = meta["numpy_rng"]
        step = int(meta["step"])
        prefix = "rng." if world.rank == 0 else f"rng.rank{world.rank}."
        if f"{prefix}torch_global" in tensors:
            torch.set_rng_state(tensors[f"{prefix}torch_global"])
            if self.device.type == "cuda" and f"{prefix}cuda" in tensors:
                torch.cuda.set_rng_state(tensors[f"{prefix}cuda"], self.device)
        else:  # a rank the saved run did not have: a stream of its own
            torch.manual_seed(self.cfg.seed + step)
        if meta.get("noise_device", "cpu") == self.device.type:
            gen.set_state(tensors["rng.noise"])
        else:  # a generator's state is for its device type: the noise draws go on from a seed of their own
            gen.manual_seed(self.cfg.seed + 1 + step)
            if world.is_main:
                self.console.print(f"[yellow]note:[/yellow] resuming a {meta.get('noise_device', 'cpu')} run on "
                                   f"{self.device.type}: the noise draws continue from a fresh seed")
        if scaler is not None and "grad_scaler" in meta:
            scaler.load_state_dict(meta["grad_scaler"])
        return step, list(meta["history"])
