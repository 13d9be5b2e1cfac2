"""Simulation: a UR5e with tactile pads and side cameras in pybullet, tasks, scripted experts.

Public entry points: :func:`make_env`, :func:`canonical_task`, :func:`scripted_expert`, :func:`benchmark_env`,
:func:`task_configs` (a task's settings without building its env);
``gymnasium.make("consensus/OccludedMarker-v0")`` (or ``SpoonReorientation-v0``, ``PuzzleInsertion-v0``) after
importing this package.
"""

from consensus_cli.sim.registry import (ALIASES, TASKS, canonical_task, make_env, register_all, scripted_expert,
                                       task_configs)

register_all()


def benchmark_env(steps: int = 200, task: str = "occluded_marker", seed: int = 0, reference: bool = False) -> dict:
    """Env steps per second with all sensors on (this process, one core), with ms per phase; see bench.py.
    ``reference=True`` times the simulator with its speed-ups off."""
    from consensus_cli.sim.bench import benchmark_env as _bench

    return _bench(steps=steps, task=task, seed=seed, reference=reference)


def compare_env_speed(steps: int = 200, task: str = "occluded_marker", seed: int = 0, rounds: int = 3) -> dict:
    """Reference and current simulator timed interleaved in this process; see bench.py."""
    from consensus_cli.sim.bench import compare_env_speed as _compare

    return _compare(steps=steps, task=task, seed=seed, rounds=rounds)


__all__ = ["ALIASES", "TASKS", "benchmark_env", "compare_env_speed", "canonical_task", "make_env", "register_all", "scripted_expert",
           "task_configs"]
