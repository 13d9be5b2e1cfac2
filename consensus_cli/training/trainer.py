"""One training loop for every model in the toolkit (expert, router, joint): AdamW, cosine schedule
with linear warm-up, an EMA of the weights, validation on mask/valid, a rich progress bar, and
resumable state saved as safetensors (never pickled).

EMA decay (Diffusion Policy's schedule): decay_t = min(1 - (1 + t)^(-power), max_decay).
"""

from __future__ import annotations

import copy
import math
import os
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
from consensus_cli.errors import ConsensusError
from consensus_cli.policy.checkpoint import TRAIN_STATE_KIND, load_tensors, save_tensors
from consensus_cli.policy.expert import to_tensors

LossFn = Callable[[nn.Module, dict, torch.Generator], tuple[Tensor, dict]]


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
    device: str = "cpu"
    val_every: int = 0  # steps between validations (0: five times per run)
    val_max_samples: int = 256
    grad_clip: float = 1.0
    stop_after: int | None = None  # stop after this many steps in this invocation; continue later with resume
    noise_draws: int = 1  # expert training: (noise, k) draws per window, the observation encoded once

    def total_steps(self, n_samples: int) -> int:
        if self.steps is not None:
            if self.steps < 1:
                raise ConsensusError(f"--steps must be >= 1, got {self.steps}")
            return self.steps
        epochs = 10 if self.epochs is None else self.epochs
        if epochs < 1:
            raise ConsensusError(f"--epochs must be >= 1, got {epochs}")
        return epochs * math.ceil(n_samples / self.batch_size)

    def check(self) -> None:
        if self.batch_size < 1:
            raise ConsensusError(f"--batch-size must be >= 1, got {self.batch_size}")
        if self.noise_draws < 1:
            raise ConsensusError(f"--noise-draws must be >= 1, got {self.noise_draws}")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ConsensusError("--device cuda was asked for but no CUDA device is available; use --device cpu")
        if self.device not in ("cpu",) and not self.device.startswith("cuda"):
            raise ConsensusError(f"unknown --device '{self.device}': use cpu or cuda")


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


def _load_optimizer_state(opt: torch.optim.Optimizer, params: list[Tensor], tensors: dict[str, Tensor]) -> None:
    for i, p in enumerate(params):
        st = {name.split(".", 2)[2]: v for name, v in tensors.items() if name.startswith(f"opt.{i}.")}
        if st:
            opt.state[p] = st


class Trainer:
    def __init__(self, model: nn.Module, loss_fn: LossFn, train: WindowSampler, valid: WindowSampler | None,
                 cfg: TrainConfig, label: str = "train", console: Console | None = None, show_progress: bool = True):
        cfg.check()
        self.model, self.loss_fn, self.train, self.valid, self.cfg = model, loss_fn, train, valid, cfg
        self.label, self.console, self.show_progress = label, console or Console(stderr=True), show_progress
        self.params = [p for p in model.parameters() if p.requires_grad]
        if not self.params:
            raise ConsensusError("nothing to train: the model has no trainable parameters")

    def _batch(self, b: dict) -> dict:
        return {"obs": to_tensors(b["obs"], self.cfg.device), "action": torch.from_numpy(b["action"]).to(self.cfg.device)}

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
            loss, _ = self.loss_fn(model, b, gen)
            total += float(loss) * len(idx[i:i + self.cfg.batch_size])
            count += len(idx[i:i + self.cfg.batch_size])
        model.train(was)
        return total / count

    def fit(self, state_path: str | os.PathLike | None = None, resume: bool = False) -> tuple[nn.Module, TrainResult]:
        """Train; returns (EMA model, result). With resume, continue from state_path's saved state."""
        cfg = self.cfg
        total = cfg.total_steps(len(self.train))
        warmup = max(1, min(cfg.warmup_steps, total // 10))
        torch.manual_seed(cfg.seed)  # the image encoders' random crops draw from torch's RNG
        rng = np.random.default_rng(cfg.seed)
        gen = torch.Generator(device=cfg.device).manual_seed(cfg.seed + 1)
        self.model.to(cfg.device).train()
        opt = torch.optim.AdamW(self.params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay, foreach=True)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(warmup, total))
        ema = EMA(self.model, cfg.ema_power, cfg.ema_max_decay)
        start, history = 0, []
        if resume:
            start, history = self._restore(state_path, opt, sched, ema, rng, gen)
            if start >= total:
                raise ConsensusError(f"the saved run already did {start} steps (>= {total}); ask for more --steps to resume")
        val_every = cfg.val_every or max(1, total // 5)
        loss_ema, train_time, seen = None, 0.0, 0
        cols = [TextColumn(f"[bold]{self.label}"), BarColumn(), MofNCompleteColumn(),
                TextColumn("loss {task.fields[loss]}"), TextColumn("val {task.fields[val]}"),
                TextColumn("{task.fields[sps]} samples/s"), TimeRemainingColumn()]
        val = None
        if not resume:
            history.append({"step": 0, "train_loss": None, "val_loss": self.validate(ema.model)})
        with Progress(*cols, console=self.console, disable=not self.show_progress, transient=False) as prog:
            task = prog.add_task(self.label, total=total, completed=start, loss="-", val="-", sps="-")
            end = total if cfg.stop_after is None else min(total, start + cfg.stop_after)
            # The next batch is gathered on a helper thread while this step runs (numpy's gather and the tensor
            # copy release the GIL). Its indices are still drawn here, in step order, so the batches are those of
            # a serial loop; the state saved for --resume is the generator's as it stood after this step's draw.
            prefetch = ThreadPoolExecutor(1, thread_name_prefix="batch")
            draw = lambda: rng.choice(len(self.train), size=min(cfg.batch_size, len(self.train)), replace=False)
            gather = lambda ix: self._batch(self.train.batch(ix))
            upcoming = None
            if start < end:
                nxt = draw()
                upcoming = (nxt, copy.deepcopy(rng.bit_generator.state), prefetch.submit(gather, nxt))
            try:
                for step in range(start, end):
                    t0 = time.perf_counter()
                    idx, rng_state, pending = upcoming
                    b = pending.result()
                    if step + 1 < end:
                        nxt = draw()
                        upcoming = (nxt, copy.deepcopy(rng.bit_generator.state), prefetch.submit(gather, nxt))
                    loss, logs = self.loss_fn(self.model, b, gen)
                    if not torch.isfinite(loss):
                        raise ConsensusError(f"training diverged at step {step} (loss {float(loss)}); lower --lr or check the data")
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    if cfg.grad_clip:
                        nn.utils.clip_grad_norm_(self.params, cfg.grad_clip)
                    opt.step()
                    sched.step()
                    ema.update(self.model)
                    seen += len(idx)
                    train_time += time.perf_counter() - t0
                    lv = float(loss.detach())
                    loss_ema = lv if loss_ema is None else 0.95 * loss_ema + 0.05 * lv
                    if (step + 1) % val_every == 0 or step + 1 in (total, end):
                        val = self.validate(ema.model)
                        history.append({"step": step + 1, "train_loss": loss_ema, "val_loss": val, **logs})
                        if state_path is not None:
                            self._save(state_path, step + 1, opt, sched, ema, rng_state, gen, history)
                    sps = seen / max(train_time, 1e-9)
                    prog.update(task, advance=1, loss=f"{loss_ema:.4f}", val="-" if val is None else f"{val:.4f}",
                                sps=f"{sps:.0f}")
            finally:
                prefetch.shutdown(wait=True, cancel_futures=True)
        elapsed = max(train_time, 1e-9)  # optimisation only, validation excluded
        result = TrainResult(steps=end, train_loss=float(loss_ema), val_loss=val, history=history,
                             samples_per_s=seen / elapsed)
        return ema.model, result

    # --- resumable state ----------------------------------------------------------------------------
    def _save(self, path, step, opt, sched, ema, rng_state, gen, history) -> None:
        tensors = {f"model.{k}": v for k, v in self.model.state_dict().items()}
        tensors.update({f"ema.{k}": v for k, v in ema.model.state_dict().items()})
        tensors.update(_flat_optimizer_state(opt, self.params))
        tensors["rng.torch_global"] = torch.get_rng_state()
        tensors["rng.noise"] = gen.get_state()
        meta = {"step": step, "ema_step": ema.step, "sched": sched.state_dict(), "numpy_rng": rng_state,
                "history": history, "config": asdict(self.cfg)}
        save_tensors(path, tensors, TRAIN_STATE_KIND, meta)

    def _restore(self, path, opt, sched, ema, rng, gen):
        if path is None or not Path(path).exists():
            raise ConsensusError(f"--resume: no saved training state at '{path}'; train without --resume first")
        tensors, meta = load_tensors(path, TRAIN_STATE_KIND, "training state")
        model_sd = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
        ema_sd = {k[4:]: v for k, v in tensors.items() if k.startswith("ema.")}
        try:
            self.model.load_state_dict(model_sd)
            ema.model.load_state_dict(ema_sd)
        except RuntimeError:
            raise ConsensusError(f"--resume: the state in '{path}' is for a different model; train from scratch") from None
        _load_optimizer_state(opt, self.params, tensors)
        sched.load_state_dict(meta["sched"])
        for group, lr in zip(opt.param_groups, sched.get_last_lr()):
            group["lr"] = lr  # the optimizer resumes at the scheduled rate, not the initial one
        ema.step = int(meta["ema_step"])
        rng.bit_generator.state = meta["numpy_rng"]
        torch.set_rng_state(tensors["rng.torch_global"])
        gen.set_state(tensors["rng.noise"])
        return int(meta["step"]), list(meta["history"])
