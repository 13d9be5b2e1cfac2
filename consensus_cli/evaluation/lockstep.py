"""Lockstep evaluation: E simulators stepped together, one batched policy call per chunk for all of them.

Each env lives in a worker process (multiprocessing spawn, one pipe each) that builds it with its
perturbations and resets or steps it on command; this process holds the one policy. Every control step it
sends an action to each live env, the workers step their simulators in parallel while it waits, and the
envs whose action queues ran empty get their chunks from ``policy.act_many`` in batched calls. When an
env's episode ends it takes the next seed.

Bitwise equal to one at a time. A sample's arithmetic in ``predict_chunk`` depends on the shapes of the
call it is in, not only on its own inputs: MKL's sgemm picks its kernel by the number of rows (1, 2-3,
>= 4 here), so the encoders' Linear heads (n_obs rows per sample) round differently at batch 1 than at
batch 2, and oneDNN's 1x1 convolution (the keypoint layer) at 16 images than at 8; torch's thread count
changes the rounding too. So every chunk, in serial runs (:func:`~consensus_cli.evaluation.rollout.run_episode`)
and lockstep runs alike, is sampled in a call of exactly :data:`POLICY_BATCH` samples (the missing ones
are throwaway copies) with :data:`POLICY_THREADS` torch threads: each env's episode is then the same bits
whichever envs share its calls and in which rows. Padding costs the serial path one extra row per chunk
(measured 0.18 s -> 0.21-0.26 s per composed chunk); a lockstep run of two envs pads only its tail.

Scheduling. The loop runs on the envs' replies: an env whose chunk still holds actions gets its next one at
once and steps while chunks are sampled for others. A chunk call of two costs far less than two calls of
one, so an env that needs a chunk waits (it is not stepped; its episode does not change) until ``batch`` envs
need one, for at most about one chunk's worth of the other envs' steps; with nothing else running it goes
padded. With more envs than cores (4 on 2) the simulators keep the cores busy while the policy samples.

Threads: one torch thread in this process (:data:`POLICY_THREADS`). Measured on the shared 2-core machine
(other processes running): a composed chunk at batch 2 took 0.27 s with one thread and 2.4-2.7 s with two
(OpenMP threads spinning against the other load); the cores go to the env workers while the policy waits.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from consensus_cli.errors import ConsensusError
from consensus_cli.evaluation.episode import (check_policy_keys, compose_video_frame, episode_result, fault_events,
                                              new_chunk, record_policy_info)

POLICY_BATCH = 2  # samples per chunk call, serial and lockstep (padded): the same shapes, the same bits
POLICY_THREADS = 1  # torch threads of the process that holds the policy during rollouts
WORKER_NICENESS = 5  # env workers yield to the process that samples the chunks (more envs than cores)
_POLL_S = 1.0  # how often an idle worker checks that its parent is alive


def supports_lockstep(policy) -> bool:
    """A policy the lockstep runner can drive: batched ``act_many`` over ``new_episode`` states, and no need
    for the env itself (privileged policies such as the scripted expert hold the env: they run in a pool)."""
    return (policy is not None and callable(getattr(policy, "act_many", None))
            and callable(getattr(policy, "new_episode", None)) and not hasattr(policy, "attach_env"))


@contextlib.contextmanager
def policy_threads(policy=None, n: int = POLICY_THREADS):
    """Run a batched policy with `n` torch threads (restored afterwards); other policies are left alone."""
    if policy is not None and not supports_lockstep(policy):
        yield
        return
    from consensus_cli.procs import torch_threads

    with torch_threads(n):
        yield


def act_padded(policy, states: Sequence, observations: Sequence[dict], batch: int = POLICY_BATCH) -> list[np.ndarray]:
    """``policy.act_many`` with every chunk sampled in a call of exactly `batch` samples.

    States whose queues hold actions just pop one; those that need a chunk go in groups of `batch`, the last
    group padded with throwaway states fed the same observation. Returns one action per state."""
    out: list[np.ndarray | None] = [None] * len(states)
    have = [i for i, st in enumerate(states) if st.actions]
    need = [i for i, st in enumerate(states) if not st.actions]
    if have:
        for i, a in zip(have, policy.act_many([states[i] for i in have], [observations[i] for i in have])):
            out[i] = a
    for g in range(0, len(need), batch):
        group = need[g:g + batch]
        pad = batch - len(group)
        sts = [states[i] for i in group] + [policy.new_episode(0) for _ in range(pad)]
        obs = [observations[i] for i in group] + [observations[group[0]]] * pad
        for i, a in zip(group, policy.act_many(sts, obs)):
            out[i] = a
    return out  # type: ignore[return-value]


# --- the env workers --------------------------------------------------------------------------------
class _Server:
    """One env and the episode it runs: what a worker does on each command (also used in-process)."""

    def __init__(self, task: str, env_kwargs: dict, perturbations: Sequence[str], keys: Sequence[str] | None):
        from consensus_cli.sim import make_env
        from consensus_cli.sim.perturbations import apply_perturbations

        self.env = apply_perturbations(make_env(task, **env_kwargs), list(perturbations))
        self.keys = list(keys) if keys else None
        self.seed, self.steps, self.info, self.record = 0, 0, {}, False

    def _obs(self, obs: dict) -> dict:
        return {k: obs[k] for k in self.keys if k in obs} if self.keys else obs

    def _frame(self, obs: dict):

        return compose_video_frame(self.env, obs) if self.record else None

    def reset(self, seed: int, options: dict | None = None, record: bool = False) -> dict:
        obs, info = self.env.reset(seed=seed, options=options)
        self.seed, self.steps, self.info, self.record = int(seed), 0, info, bool(record)
        return {"obs": self._obs(obs), "obs_keys": sorted(obs), "info": info, "frame": self._frame(obs)}

    def step(self, action) -> dict:

        error, frame = None, None
        try:
            obs, _, term, trunc, info = self.env.step(action)
            self.info = info
        except ConsensusError as e:  # a bad action ends the episode as a failure (as run_episode)
            obs, error, term, trunc = None, str(e), False, True
        self.steps += 1
        if error is None:
            frame = self._frame(obs)
        done = bool(term or trunc)
        return {"obs": None if obs is None else self._obs(obs), "info": self.info, "done": done, "frame": frame,
                "result": episode_result(self.env, self.seed, self.steps, self.info, error) if done else None}

    def close(self) -> None:
        self.env.close()


def _worker_main(conn, parent_pid: int, task: str, env_kwargs: dict, perturbations: list, keys) -> None:
    """A worker's life: build the env, then serve reset/step commands until closed or orphaned."""
    from consensus_cli.procs import die_with_parent

    die_with_parent(parent_pid)  # also when the parent is SIGKILLed and cannot close us
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the parent, which closes the workers
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with contextlib.suppress(OSError):
        os.nice(WORKER_NICENESS)  # the policy's process is the critical path: it gets a core when it samples
    server = None
    try:
        server = _Server(task, env_kwargs, perturbations, keys)
        conn.send(("ok", None))
        while True:
            if not conn.poll(_POLL_S):
                if os.getppid() != parent_pid:  # the parent died without closing us
                    break
                continue
            try:
                cmd, args = conn.recv()
            except (EOFError, OSError):
                break
            if cmd == "close":
                break
            try:
                conn.send(("ok", getattr(server, cmd)(*args)))
            except ConsensusError as e:
                conn.send(("user_error", str(e)))
            except Exception:
                conn.send(("error", traceback.format_exc()))
    except ConsensusError as e:
        _send_quietly(conn, ("user_error", str(e)))
    except Exception:
        _send_quietly(conn, ("error", traceback.format_exc()))
    finally:
        if server is not None:
            server.close()
        conn.close()


def _send_quietly(conn, msg) -> None:
    with contextlib.suppress(Exception):
        conn.send(msg)


class EnvWorkers:
    """`n` env worker processes (spawned, daemon) behind pipes; ``send(i, cmd, *args)`` then ``recv(i)``
    lets them run in parallel. Use as a context manager: the workers are closed (or killed) on exit,
    also after an error or a KeyboardInterrupt."""

    def __init__(self, n: int, task: str, env_kwargs: dict | None = None, perturbations: Sequence[str] = (),
                 keys: Sequence[str] | None = None):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self.procs, self.conns = [], []
        try:
            for _ in range(n):
                parent, child = ctx.Pipe()
                p = ctx.Process(target=_worker_main, daemon=True, name="consensus-env",
                                args=(child, os.getpid(), task, dict(env_kwargs or {}), list(perturbations),
                                      list(keys) if keys else None))
                p.start()
                child.close()
                self.procs.append(p)
                self.conns.append(parent)
            for i in range(n):
                self.recv(i)  # built
        except BaseException:
            self.close()
            raise

    def __len__(self) -> int:
        return len(self.conns)

    def send(self, i: int, cmd: str, *args) -> None:
        self.conns[i].send((cmd, args))

    def recv(self, i: int):
        try:
            status, value = self.conns[i].recv()
        except (EOFError, OSError):
            self.procs[i].join(2.0)
            raise RuntimeError(f"env worker {i} died (exit code {self.procs[i].exitcode})") from None
        if status == "user_error":
            raise ConsensusError(value)
        if status == "error":
            raise RuntimeError(f"env worker {i} failed:\n{value}")
        return value

    def close(self, timeout_s: float = 5.0) -> None:
        for c in self.conns:
            _send_quietly(c, ("close", ()))
        deadline = time.monotonic() + timeout_s
        for p in self.procs:
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.terminate()
                p.join(1.0)
            if p.is_alive():
                p.kill()
                p.join(1.0)
        for c in self.conns:
            c.close()
        self.procs, self.conns = [], []

    def __enter__(self) -> "EnvWorkers":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LocalEnvs:
    """The EnvWorkers interface over envs in this process (one env: the serial path of a lockstep loop)."""

    def __init__(self, n: int, task: str, env_kwargs: dict | None = None, perturbations: Sequence[str] = (),
                 keys: Sequence[str] | None = None):
        self.servers = [_Server(task, dict(env_kwargs or {}), perturbations, keys) for _ in range(n)]
        self.replies: list[Any] = [None] * n

    def __len__(self) -> int:
        return len(self.servers)

    def send(self, i: int, cmd: str, *args) -> None:
        self.replies[i] = getattr(self.servers[i], cmd)(*args)

    def recv(self, i: int):
        return self.replies[i]

    def close(self) -> None:
        for s in self.servers:
            s.close()
        self.servers = []

    def __enter__(self) -> "LocalEnvs":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- lockstep rollouts ------------------------------------------------------------------------------
@dataclass
class _Slot:
    seed: int
    state: Any
    obs: dict
    policy_info: dict = field(default_factory=dict)
    frames: list | None = None
    waited: int = 0  # other envs' replies since this env began to wait for a full batch
    resetting: bool = False
    chunks: int = 0  # chunks sampled for this episode (per-chunk progress)


def lockstep_rollouts(policy, *, task: str, seeds: Sequence[int], perturbations: Sequence[str] = (), workers: int = 2,
                      env_kwargs: dict | None = None, record: set[int] | frozenset = frozenset(),
                      progress: Callable | None = None, batch: int = POLICY_BATCH,
                      chunk_progress: Callable[..., None] | None = None, units: int = 1):
    """Episodes on `seeds` with `workers` envs in lockstep; returns (EpisodeResults in seed order, {seed: frames}
    for the seeds in `record`). Each result equals ``run_episode``'s for its seed, bit for bit.

    The loop is driven by the envs' replies: an env whose chunk still holds actions gets its next one at
    once, so it steps while this process samples other envs' chunks; envs that need a chunk wait for
    ``batch`` of them to need one (at most about one chunk's worth of the others' steps), then get it
    from one call. With more envs than cores (e.g. 4 on 2) the cores stay busy while the policy samples.
    ``chunk_progress(advance=k)``: once per chunk sampled, and with an episode's unused chunks when it ends
    (``units`` per episode in all: ``episode.chunk_units``, as a serial run counts them)."""
    from multiprocessing.connection import wait as wait_any


    if not supports_lockstep(policy):
        raise ConsensusError(f"{type(policy).__name__} has no act_many: lockstep rollouts need a composed policy")
    keys = list(getattr(policy, "obs_keys", None) or [])
    from consensus_cli.procs import cap_workers

    pending = deque(int(s) for s in seeds)
    n = cap_workers(workers, len(pending), per_cpu=2)  # envs wait while the policy samples: 2 per core pay
    results, frames = [], {}
    max_wait = max(1, int(getattr(policy, "n_action_steps", 8))) * max(1, n - 1)
    slots: list[_Slot | None] = [None] * n
    busy: set[int] = set()  # envs resetting or stepping: a reply will come
    ready: set[int] = set()  # envs whose observation waits for an action

    with policy_threads(policy), EnvWorkers(n, task, env_kwargs, perturbations, keys) as envs:
        conn_of = {id(c): i for i, c in enumerate(envs.conns)}

        def start(i: int) -> None:
            if not pending:
                slots[i] = None
                return
            seed = pending.popleft()
            envs.send(i, "reset", seed, None, seed in record)
            slots[i] = _Slot(seed, policy.new_episode(0), {}, frames=[] if seed in record else None, resetting=True)
            busy.add(i)

        def dispatch(idx: list[int]) -> None:
            actions = act_padded(policy, [slots[i].state for i in idx], [slots[i].obs for i in idx], batch)
            for i, a in zip(idx, actions):
                record_policy_info(slots[i].policy_info, slots[i].state.last_info)
                if chunk_progress is not None and new_chunk(slots[i].state.last_info) and slots[i].chunks < units:
                    slots[i].chunks += 1
                    chunk_progress(advance=1)
                slots[i].waited = 0
                envs.send(i, "step", a)
                ready.discard(i)
                busy.add(i)

        def receive(i: int) -> None:
            r = envs.recv(i)
            busy.discard(i)
            s = slots[i]
            for j in ready:
                slots[j].waited += 1
            if s.resetting:
                s.resetting = False
                check_policy_keys(keys, r["obs_keys"])
            if s.frames is not None and r["frame"] is not None:
                s.frames.append(r["frame"])
            if r.get("done"):
                res = r["result"]
                res.policy_info = s.policy_info
                res.faults = fault_events(s.state)
                if chunk_progress is not None:
                    chunk_progress(advance=units - s.chunks)
                results.append(res)
                if s.frames is not None:
                    frames[s.seed] = s.frames
                if progress:
                    progress(res)
                start(i)
            else:
                s.obs = r["obs"]
                ready.add(i)

        for i in range(n):
            start(i)
        while busy or ready:
            queued = [i for i in sorted(ready) if slots[i].state.actions]
            if queued:  # first the envs that only pop an action: they step while the chunks are sampled
                dispatch(queued)
            need = sorted((i for i in ready if not slots[i].state.actions), key=lambda i: (-slots[i].waited, i))
            full = len(need) - len(need) % batch
            for g in range(0, full, batch):
                dispatch(need[g:g + batch])
            rest = need[full:]
            if rest and (not busy or any(slots[i].waited >= max_wait for i in rest)):
                dispatch(rest)  # no partner will come soon enough: a padded call
            if busy:
                for c in wait_any([envs.conns[i] for i in busy]):
                    receive(conn_of[id(c)])
    results.sort(key=lambda r: r.seed)
    return results, frames


# --- throughput ---------------------------------------------------------------------------------------
