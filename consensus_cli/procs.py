"""Worker processes: how many a command may start, and tying each one's life to its parent's.

    cap_workers(1000, 10)  -> 2 on a 2-core machine, saying on stderr "--workers 1000 capped to 2: ..."
    cap_workers(0, 10)     -> a one-line ConsensusError

Every place that spawns workers (lockstep env workers, rollout and collection pools, the recipe runner's
training processes) asks :func:`cap_workers` first, and runs :func:`die_with_parent` first thing in each
worker: on Linux the kernel sends the worker SIGKILL the moment its parent dies (prctl PR_SET_PDEATHSIG),
elsewhere (and in case the parent died before the prctl call) a daemon thread watches the parent's pid.
A worker has nobody to report to once its parent is gone, and everything it writes goes through
fileio.atomic_path, so killing it tears nothing.

No torch here: the CLI imports this module at start-up.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time

from consensus_cli.errors import ConsensusError

_PR_SET_PDEATHSIG = 1  # linux/prctl.h
WATCH_INTERVAL_S = 0.5
_said: set[str] = set()


def machine_cpus() -> int:
    """CPUs this process may run on (its affinity mask: a container's or taskset's share, not the host's)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def torch_threads(n: int):
    """torch's intra-op thread count set to ``n`` for the block, then restored (torch is imported only here)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def cap_workers(requested: int, work: int, *, flag: str = "--workers", what: str = "episodes",
                per_cpu: int = 1, quiet: bool = False) -> int:
    """The number of worker processes to start for `work` items when `requested` were asked for: at most
    one per item and `per_cpu` per CPU of this process (``per_cpu=2`` where workers wait on this process,
    as lockstep envs wait for the policy's chunks). Says on stderr when it caps (once per message per
    process); 0 or a negative number is a one-line ConsensusError naming `flag`."""
    try:
        n = int(requested)
    except (TypeError, ValueError):
        raise ConsensusError(f"{flag} must be a whole number of processes, got {requested!r}") from None
    if n < 1:
        raise ConsensusError(f"{flag} must be >= 1 (1 runs everything in this process), got {requested}")
    cpus = machine_cpus()
    limit = max(1, per_cpu * cpus)
    work = max(1, int(work))
    capped = min(n, limit, work)
    if capped < n and not quiet:
        why = []
        if limit < n:
            why.append(f"this process may use {cpus} CPU{'s' if cpus != 1 else ''}"
                       + (f" ({per_cpu} workers each)" if per_cpu != 1 else ""))
        if work < n:
            why.append(f"{what}: {work}")
        msg = f"{flag} {n} capped to {capped}: {'; '.join(why)}"
        if msg not in _said:
            _said.add(msg)
            print(msg, file=sys.stderr, flush=True)
    return capped


def _watch_parent(parent_pid: int) -> None:
    while True:
        if os.getppid() != parent_pid:
            os._exit(1)  # the parent is gone: nobody will read what this worker makes
        time.sleep(WATCH_INTERVAL_S)


def _parent_pid() -> int | None:
    import multiprocessing as mp

    parent = mp.parent_process()
    return parent.pid if parent is not None else None


def die_with_parent(parent_pid: int | None = None) -> None:
    """Run first in a spawned worker: it exits when its parent (`parent_pid`, default the process that
    spawned it) dies, also when the parent is SIGKILLed and cannot close it. Safe to call twice."""
    if parent_pid is None:
        parent_pid = _parent_pid()
    if parent_pid is None or parent_pid == os.getpid():
        return  # not a spawned worker: never tie the main process to its shell
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # the watcher below still covers it
    if os.getppid() != parent_pid:  # the parent died before the prctl call could arm
        os._exit(1)
    if not any(t.name == "consensus-parent-watch" for t in threading.enumerate()):
        threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True, name="consensus-parent-watch").start()


def worker_initializer(init=None):
    """A picklable Pool/ProcessPoolExecutor initializer: die_with_parent, then `init(*args)`."""
    import functools

    return functools.partial(_init_then, init)


def _init_then(init, *args) -> None:
    die_with_parent()
    if init is not None:
        init(*args)
