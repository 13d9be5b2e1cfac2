"""What a training leaves to look at: TensorBoard event files and a loss-curve PNG.

    <out>.tb/         TensorBoard logs (tensorboard --logdir <out>.tb): loss/train and lr at every step,
                      loss/train_ema and loss/val at every validation
    <out>.loss.png    the loss curve: the training loss of every step of this invocation, and the smoothed
                      training loss and validation loss at every validation of the whole run

(`<out>` is the expert file for train-expert, the router file for a learned router, `<dir>/train` for a joint
training.) A resumed run appends to the same logs (TensorBoard drops what the interrupted run logged after the
state it resumes from); a fresh run replaces the old event files. Under torchrun rank 0 alone writes both.
The curve of the validations is also kept in the training state's `history`, as before.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from consensus_cli.fileio import png_figure


def log_paths(out: str | os.PathLike) -> tuple[Path, Path]:
    """(TensorBoard folder, loss-curve PNG) of a training whose output is `out`."""
    return Path(str(out) + ".tb"), Path(str(out) + ".loss.png")


class RunLog:
    """The TensorBoard writer and the loss curve of one invocation of Trainer.fit (rank 0 only)."""

    def __init__(self, log_dir: str | os.PathLike | None, curve: str | os.PathLike | None, start: int,
                 resume: bool, label: str):
        self.curve, self.label, self.writer = (None if curve is None else Path(curve)), label, None
        self.steps: list[int] = []
        self.losses: list[float] = []
        if log_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            log_dir = Path(log_dir)
            if not resume and log_dir.is_dir():  # a fresh run: the old run's events would mix into its curves
                for old in log_dir.glob("events.out.tfevents.*"):
                    old.unlink()
            # a resumed run: TensorBoard drops what the interrupted run logged after the step it resumes from
            self.writer = SummaryWriter(str(log_dir), purge_step=start + 1 if resume else None)

    def step(self, step: int, loss: float, lr: float) -> None:
        self.steps.append(step)
        self.losses.append(loss)
        if self.writer is not None:
            self.writer.add_scalar("loss/train", loss, step)
            self.writer.add_scalar("lr", lr, step)

    def validation(self, step: int, train_ema: float | None, val: float | None) -> None:
        if self.writer is None:
            return
        if train_ema is not None:
            self.writer.add_scalar("loss/train_ema", train_ema, step)
        if val is not None:
            self.writer.add_scalar("loss/val", val, step)

    def close(self, history: list[dict]) -> None:
        """Flush the logs and write the loss curve (atomically)."""
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if self.curve is not None:
            write_loss_curve(self.curve, self.steps, self.losses, history, self.label)


def write_loss_curve(path: Path, steps: list[int], losses: list[float], history: list[dict], label: str) -> None:
    ok = lambda v: v is not None and math.isfinite(v)
    ema = [(h["step"], h["train_loss"]) for h in history if ok(h.get("train_loss"))]
    val = [(h["step"], h["val_loss"]) for h in history if ok(h.get("val_loss"))]
    with png_figure(path, figsize=(6.4, 3.6), dpi=80) as (fig, ax):
        if steps:
            ax.plot(steps, losses, lw=0.6, alpha=0.45, color="tab:blue", label="training loss (each step)")
        if ema:
            ax.plot(*zip(*ema), "o-", ms=3, color="tab:blue", label="training loss (smoothed)")
        if val:
            ax.plot(*zip(*val), "s-", ms=3, color="tab:orange", label="validation loss")
        values = [v for v in losses if ok(v)] + [v for _, v in ema + val]
        if values and min(values) > 0:
            ax.set_yscale("log")
        ax.set_xlabel("optimizer step")
        ax.set_ylabel("loss")
        ax.set_title(label, fontsize=9)
        if steps or ema or val:
            ax.legend(fontsize=7)
