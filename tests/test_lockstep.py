"""Lockstep evaluation: envs in worker processes, chunks batched across them, per-seed results bitwise equal to
one episode at a time; the workers are gone after a run, after an error, and when their parent dies."""

import multiprocessing as mp
import os
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from consensus_cli.errors import ConsensusError
from consensus_cli.evaluation.lockstep import EnvWorkers, act_padded, lockstep_rollouts
from consensus_cli.evaluation.rollout import run_rollouts
from consensus_cli.policy.composed import ComposedPolicy, SilenceGate, load_policy

SHORT = {"time_limit_s": 1.2}  # 12 control steps: two chunks of 8 actions


class Recording(ComposedPolicy):
    """The composed policy, recording every action it returns in last_info (so in the episode's policy_info):
    equal policy_info then means bitwise equal actions."""

    def act_many(self, states, observations):
        actions = super().act_many(states, observations)
        for st, a in zip(states, actions):
            st.last_info = {**st.last_info, "action": a.astype(np.float64).tolist()}
        return actions


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
    """Untrained tiny rgb and tactile experts with the simulator's shapes, composed 0.5 / 0.5 with the gate."""
    from consensus_cli.evaluation.bench import build_default_policies

    return build_default_policies(tmp_path_factory.mktemp("lockstep"), "tiny", gate=SilenceGate())[0]


def _recording(path):
    pol = load_policy(path)
    pol.__class__ = Recording
    return pol


def _our_env_workers() -> list:
    return [p for p in mp.active_children() if p.name == "consensus-env"]


def test_lockstep_equals_serial_per_seed(tiny_policy, one_thread):
    kw = dict(task="occluded-marker", seed=3000, env_kwargs=SHORT, video_episodes=1)
    serial, serial_video = run_rollouts(_recording(tiny_policy), episodes=4, workers=1, **kw)
    assert all(len(e.policy_info["action"]) == e.steps == 12 for e in serial.episodes)
    for workers, episodes in ((2, 3), (3, 4)):  # 3 envs: partial batches wait for a partner, or go padded
        lock, lock_video = run_rollouts(_recording(tiny_policy), episodes=episodes, workers=workers, **kw)
        assert [e.seed for e in lock.episodes] == list(range(3000, 3000 + episodes))
        for a, b in zip(serial.episodes, lock.episodes):
            assert a.to_dict() == b.to_dict(), a.seed  # success, steps, time, sub-tasks, events, policy_info
        assert len(lock_video) == 1 and len(lock_video[0]) == len(serial_video[0]) == 13
        assert all(np.array_equal(f, g) for f, g in zip(serial_video[0], lock_video[0]))
        assert not _our_env_workers()


def test_rows_do_not_depend_on_their_batch(tiny_policy, one_thread):
    """The fixed chunk batch: an episode's actions are the same bits alone (padded) or beside another."""
    from consensus_cli.sim import make_env

    pol = load_policy(tiny_policy)
    env = make_env("occluded_marker", **SHORT)
    obs = []
    for s in (11, 12):
        o, _ = env.reset(seed=s)
        obs.append({k: o[k] for k in pol.obs_keys})
    env.close()
    alone = [act_padded(pol, [pol.new_episode(0)], [o])[0] for o in obs]
    both = act_padded(pol, [pol.new_episode(0), pol.new_episode(0)], obs)
    swapped = act_padded(pol, [pol.new_episode(0), pol.new_episode(0)], obs[::-1])
    for i in range(2):
        assert np.array_equal(alone[i], both[i]) and np.array_equal(alone[i], swapped[1 - i])


def test_workers_closed_after_an_error(tiny_policy, one_thread):
    pol = load_policy(tiny_policy)

    def stop(_):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        lockstep_rollouts(pol, task="occluded_marker", seeds=[1, 2, 3], workers=2, env_kwargs=SHORT, progress=stop)
    assert not _our_env_workers()
    with pytest.raises(ConsensusError, match="no_such_option"):  # a worker's user error comes back as one
        EnvWorkers(1, "occluded_marker", {"no_such_option": 1})
    assert not _our_env_workers()
    with pytest.raises(ConsensusError, match="needs observation keys"):
        pol.obs_keys = pol.obs_keys + ["no_such_camera"]
        lockstep_rollouts(pol, task="occluded_marker", seeds=[1], workers=2, env_kwargs=SHORT)
    assert not _our_env_workers()


def test_workers_exit_when_the_parent_dies(tmp_path):
    script = textwrap.dedent("""
        import os, sys
        from consensus_cli.evaluation.lockstep import EnvWorkers
        if __name__ == "__main__":
            envs = EnvWorkers(1, "occluded_marker")
            print(envs.procs[0].pid, flush=True)
            os._exit(0)  # no clean-up: the worker must notice on its own
    """)
    (tmp_path / "orphan.py").write_text(script)
    out = subprocess.run([sys.executable, str(tmp_path / "orphan.py")], capture_output=True, text=True, timeout=120)
    pid = int(out.stdout.split()[-1])
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and _alive(pid):
        time.sleep(0.2)
    assert not _alive(pid)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"  # a zombie has exited
    except FileNotFoundError:
        return False
    except OSError:
        try:
            os.kill(pid, 0)
            return True
        except ProcessLookupError:
            return False
