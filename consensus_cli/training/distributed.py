"""Data-parallel training under torchrun (or any launcher that sets torchrun's variables).

    torchrun --nproc-per-node 4 -m consensus_cli train-expert --modality rgb --batch-size 256 ...

Every process is told its place by RANK, WORLD_SIZE and LOCAL_RANK (MASTER_ADDR and MASTER_PORT say where
rank 0 listens). With a WORLD_SIZE above 1 the trainer joins the process group (NCCL on GPUs, gloo on CPUs),
wraps the model in DistributedDataParallel and splits each step's batch: every rank draws the same global
batch from the same sampler RNG, as one process would, and trains on its rows of it, so that the averaged
gradient is the one-process gradient up to float rounding. Rank 0 alone writes files and shows progress.

Multi-node is torchrun's own: `--nnodes 2 --node-rank I --rdzv-endpoint host:port` on each machine.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from consensus_cli.errors import ConsensusError


@dataclass(frozen=True)
class World:
    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        return self.size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def rows(self, n: int) -> tuple[int, int]:
        """This rank's rows [start, stop) of a global batch of n windows (the first n % size ranks get one more)."""
        base, extra = divmod(n, self.size)
        start = self.rank * base + min(self.rank, extra)
        return start, start + base + (1 if self.rank < extra else 0)


def world_from_env() -> World:
    """The launcher's RANK / WORLD_SIZE / LOCAL_RANK, or one process where they are not set."""
    if "WORLD_SIZE" not in os.environ or "RANK" not in os.environ:
        return World()
    try:
        size, rank = int(os.environ["WORLD_SIZE"]), int(os.environ["RANK"])
        local = int(os.environ.get("LOCAL_RANK", rank))
    except ValueError:
        raise ConsensusError("RANK / WORLD_SIZE / LOCAL_RANK must be integers (as torchrun sets them)") from None
    if size < 1 or not 0 <= rank < size:
        raise ConsensusError(f"RANK {rank} is not a rank of a WORLD_SIZE of {size}")
    return World(rank=rank, size=size, local_rank=local)


def current_world() -> World:
    """The process group this process trains in (one process when none has been joined)."""
    if dist.is_available() and dist.is_initialized():
        return World(rank=dist.get_rank(), size=dist.get_world_size(),
                     local_rank=int(os.environ.get("LOCAL_RANK", dist.get_rank())))
    return World()


def is_main_process() -> bool:
    return current_world().is_main


def rank_device(spec: str) -> str:
    """The device this rank trains on for `--device spec`: under a launcher with several processes,
    auto and cuda take the process's own GPU, cuda:LOCAL_RANK."""
    from consensus_cli.devices import resolve_device

    w = world_from_env()
    text = str(spec).strip().lower()
    if w.distributed and text == f"cuda:{w.local_rank}":
        text = "cuda"  # already this rank's own GPU (a config checked twice)
    if not w.distributed or text not in ("auto", "cuda"):
        if w.distributed and text.startswith("cuda:"):
            raise ConsensusError(f"--device {spec} under torchrun: every process takes its own GPU (cuda:LOCAL_RANK); "
                                 "pass --device cuda or auto, and pick GPUs with CUDA_VISIBLE_DEVICES")
        return str(resolve_device(spec))
    dev = resolve_device(spec)
    if dev.type != "cuda":
        return str(dev)
    n = torch.cuda.device_count()
    if w.local_rank >= n:
        raise ConsensusError(f"LOCAL_RANK {w.local_rank} has no GPU of its own: this node shows {n}; "
                             f"run torchrun --nproc-per-node {n} or fewer")
    return f"cuda:{w.local_rank}"


def init_from_env(device: str) -> World:
    """Join the launcher's process group (once) where WORLD_SIZE > 1; NCCL for CUDA, gloo otherwise."""
    w = world_from_env()
    if not w.distributed:
        return current_world()
    if not dist.is_available():
        raise ConsensusError("this torch build has no torch.distributed: run one process, without torchrun")
    if not dist.is_initialized():
        for var in ("MASTER_ADDR", "MASTER_PORT"):
            if var not in os.environ:
                raise ConsensusError(f"WORLD_SIZE is {w.size} but {var} is not set: launch with torchrun, which sets it")
        dev = torch.device(device)
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
            dist.init_process_group("nccl", rank=w.rank, world_size=w.size)
        else:
            dist.init_process_group("gloo", rank=w.rank, world_size=w.size)
    return current_world()


def shutdown(wait: bool = True) -> None:
    """Leave the process group, if this process joined one: after every rank got here (wait), or at once (after
    an error on this rank, so that the others fail on their next collective instead of waiting for it)."""
    if dist.is_available() and dist.is_initialized():
        try:
            if wait:
                dist.barrier()
        finally:
            dist.destroy_process_group()


@contextlib.contextmanager
def session():
    """Around a command that may train under torchrun: leave the process group at its end."""
    try:
        yield
    except BaseException:
        shutdown(wait=False)
        raise
    shutdown()


def all_gather_states(state: torch.Tensor) -> list[torch.Tensor]:
    """Every rank's copy of a small CPU tensor (RNG states), in rank order, on every rank."""
    out: list = [None] * dist.get_world_size()
    dist.all_gather_object(out, state)
    return out
