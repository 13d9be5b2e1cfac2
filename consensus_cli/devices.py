"""Where a network runs and at which precision: one place that turns `--device` and `--precision` into torch
objects, with one clear line for what the machine cannot do.

    resolve_device("auto")      -> cuda:0 where a CUDA GPU is visible, else mps (Apple GPU), else cpu
    resolve_device("cuda:1")    -> that GPU, or an error naming how many there are
    resolve_precision("bf16", device) -> a Precision whose autocast() runs the forward pass in bfloat16

Mixed precision is for GPUs only. On the CPU, fp16 is refused (no fp16 arithmetic units; autocast on the CPU
would only be slower and less exact), and so is bf16: on the project's 2-core EPYC (AVX512-BF16, no AMX)
a bf16-autocast training step measured 1.00x (rgb expert) and 1.16x (tactile) the speed of fp32, too little
to give up the byte-for-byte reproducible CPU training that fp32 gives. On Apple's mps only fp32 is offered for now: autocast
and grad scaling there are newer in torch and untested here.

torch is imported inside the functions, so that the CLI can import this module without paying for torch.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

from consensus_cli.errors import ConsensusError

if TYPE_CHECKING:
    import torch

DEVICE_HELP = "auto (a GPU where there is one, else cpu), cpu, cuda, cuda:N or mps."
PRECISIONS = ("fp32", "bf16", "fp16")
PRECISION_HELP = "fp32, or on a GPU bf16 or fp16 mixed precision (autocast; fp16 with grad scaling)."


def _mps_available() -> bool:
    import torch

    mps = getattr(torch.backends, "mps", None)
    return bool(mps is not None and mps.is_available())


def resolve_device(spec: "str | torch.device | None" = "auto", flag: str = "--device") -> "torch.device":
    """The torch.device that `spec` (auto, cpu, cuda, cuda:N, mps) names on this machine, or a one-line
    ConsensusError saying why it cannot be had and what to pass instead."""
    import torch

    if isinstance(spec, torch.device):
        spec = str(spec)
    text = "auto" if spec is None else str(spec).strip().lower()
    if text == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", torch.cuda.current_device())
        if _mps_available():
            return torch.device("mps")
        return torch.device("cpu")
    if text == "cpu":
        return torch.device("cpu")
    if text == "mps":
        if not _mps_available():
            raise ConsensusError(f"{flag} mps: no Apple GPU is visible (torch.backends.mps.is_available() is False); "
                                 f"use {flag} cpu or auto")
        return torch.device("mps")
    if text == "cuda" or text.startswith("cuda:"):
        index = None
        if text != "cuda":
            tail = text[5:]
            if not tail.isdigit():
                raise ConsensusError(f"{flag} {spec}: a CUDA device is cuda or cuda:N with N a GPU index, e.g. cuda:0")
            index = int(tail)
        if not torch.cuda.is_available():
            raise ConsensusError(f"{flag} {spec}: no CUDA device is visible (torch.cuda.is_available() is False); "
                                 f"use {flag} cpu or auto")
        n = torch.cuda.device_count()
        if index is None:
            return torch.device("cuda", torch.cuda.current_device())
        if index >= n:
            raise ConsensusError(f"{flag} {spec}: this machine shows {n} CUDA device{'s' if n != 1 else ''} "
                                 f"(cuda:0{f' .. cuda:{n - 1}' if n > 1 else ''}); pick one of those")
        return torch.device("cuda", index)
    raise ConsensusError(f"unknown {flag} '{spec}': use {DEVICE_HELP}")


@dataclass(frozen=True)
class Precision:
    """A training precision on one device: `autocast()` around the forward pass, a grad scaler for fp16."""

    name: str  # fp32, bf16 or fp16
    device_type: str  # cpu, cuda, mps

    @property
    def dtype(self) -> "torch.dtype | None":
        import torch

        return {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[self.name]

    @property
    def needs_grad_scaler(self) -> bool:
        """fp16 gradients underflow without loss scaling; bf16 has fp32's exponent range and needs none."""
        return self.name == "fp16"

    def autocast(self):
        import torch

        if self.dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device_type, dtype=self.dtype)

    def grad_scaler(self):
        """A torch.amp.GradScaler for fp16 (None otherwise)."""
        import torch

        return torch.amp.GradScaler(self.device_type) if self.needs_grad_scaler else None


def resolve_precision(name: str | None, device: "torch.device | str", flag: str = "--precision") -> Precision:
    """The Precision `name` (fp32, bf16, fp16) gives on `device`, or a one-line ConsensusError."""
    import torch

    text = "fp32" if name is None else str(name).strip().lower()
    text = {"float32": "fp32", "bfloat16": "bf16", "float16": "fp16", "half": "fp16"}.get(text, text)
    if text not in PRECISIONS:
        raise ConsensusError(f"unknown {flag} '{name}': use fp32, bf16 or fp16")
    device = torch.device(device) if not isinstance(device, torch.device) else device
    if text == "fp32":
        return Precision("fp32", device.type)
    if device.type == "cpu":
        why = ("the CPU has no fp16 arithmetic" if text == "fp16" else
               "bf16 on the CPU is slower than fp32 here and not reproducible byte for byte")
        raise ConsensusError(f"{flag} {text} is GPU mixed precision, but training runs on the CPU ({why}); "
                             f"use {flag} fp32 or a GPU (--device cuda)")
    if device.type == "mps":
        raise ConsensusError(f"{flag} {text}: mixed precision is offered on CUDA GPUs only; use {flag} fp32 on mps")
    if device.type == "cuda" and text == "bf16" and not torch.cuda.is_bf16_supported():
        raise ConsensusError(f"{flag} bf16: {torch.cuda.get_device_name(device)} has no bfloat16 support "
                             f"(Ampere or newer has); use {flag} fp16 or fp32")
    return Precision(text, device.type)


def check_device_options(device, precision=None) -> None:
    """--device (and --precision) checked before any file is read: a missing GPU is one line, at once."""
    dev = resolve_device(getattr(device, "value", device))
    if precision is not None:
        resolve_precision(getattr(precision, "value", precision), dev)
