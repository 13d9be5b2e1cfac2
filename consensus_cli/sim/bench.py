"""Env throughput benchmark: steps per second with both cameras, tactile and point cloud on."""

from __future__ import annotations

import time


def benchmark_env(steps: int = 200, task: str = "occluded_marker", seed: int = 0) -> dict:
    """Run the scripted expert for `steps` env steps (resetting as episodes end) and time it.

    Returns ``{"steps": n, "seconds": s, "steps_per_s": n/s, "ms_per_step": ..., "resets": k}``;
    reset time is excluded (it is timed separately as ``ms_per_reset``). Single process, so one core.
    """
    from consensus_cli.sim.registry import make_env, scripted_expert

    env = make_env(task)
    expert = scripted_expert(task)
    expert.attach_env(env)
    step_time = reset_time = 0.0
    resets, done, n, ep = 0, True, 0, 0
    obs = None
    while n < steps:
        if done:
            t0 = time.perf_counter()
            obs, _ = env.reset(seed=seed + ep)
            reset_time += time.perf_counter() - t0
            expert.reset()
            resets += 1
            ep += 1
        a = expert.act(obs)
        t0 = time.perf_counter()
        obs, _, term, trunc, _ = env.step(a)
        step_time += time.perf_counter() - t0
        done = term or trunc
        n += 1
    env.close()
    return {
        "steps": n,
        "seconds": step_time,
        "steps_per_s": n / step_time,
        "ms_per_step": 1000 * step_time / n,
        "resets": resets,
        "ms_per_reset": 1000 * reset_time / max(resets, 1),
    }
