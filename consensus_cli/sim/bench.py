"""Env throughput benchmark: steps per second with both cameras, tactile and point cloud on.

What made the simulator faster (measured on the shared 2-core machine, reference and current timed
interleaved in one process by :func:`compare_env_speed`; the reference is ``SimConfig.reference()``):

- physics (24 steps at 240 Hz x 150 solver iterations, ~10 ms of the step, unchanged in kind): the UR5e's
  base and shoulder stood on the table in a permanent contact that every solver iteration carried
  through the arm; without it (``robot_table_contact=False``) physics took 9.2 instead of 10.2 ms per
  step (502 marker steps, interleaved; single runs vary by +-20% on this machine). The arm then tracks
  up to ~2 mm differently. Scripted success on seeds 1000-1099: marker 100/100, puzzle 100/100, but
  spoon 93/100 (100/100 with the contact), so the spoon task keeps it. Not taken: fewer solver
  iterations while the hand is 2 cm from everything (it is that close most of the time: no gain),
  160 Hz or 120 Hz physics (1.5-1.8x, but 120 Hz lost a marker episode and both change the spoon's
  pivot in an open-loop replay).
- cameras (8.0 ms -> 3.3 ms): static bodies rendered once, moving ones composited; exact.
- tactile (3.8 ms -> 1.7 ms on the marker task): no rays for a pad without contact force; exact.
"""

from __future__ import annotations

import time

PHASES = ("physics", "ik", "cameras", "tactile", "pointcloud", "state", "evaluate")


def benchmark_env(steps: int = 200, task: str = "occluded_marker", seed: int = 0, reference: bool = False) -> dict:
    """Run the scripted expert for `steps` env steps (resetting as episodes end) and time it.

    Returns ``{"steps": n, "seconds": s, "steps_per_s": n/s, "ms_per_step": ..., "resets": k}``;
    reset time is excluded (it is timed separately as ``ms_per_reset``). Single process, so one core.
    Also ``ms_<phase>`` per step for the phases of ``env.step`` (physics, ik, cameras, tactile,
    pointcloud, state, evaluate) and ``ms_other`` for the rest (action checks, bookkeeping).
    ``reference=True`` times the simulator with its speed-ups off (``SimConfig.reference()``).
    """
    from consensus_cli.sim.registry import make_env, scripted_expert, task_configs

    kwargs = {}
    if reference:
        kwargs["sim"] = task_configs(task)[1].reference()
    env = make_env(task, **kwargs)
    expert = scripted_expert(task)
    expert.attach_env(env)
    step_time = reset_time = 0.0
    resets, done, n, ep = 0, True, 0, 0
    obs = None
    phases: dict[str, float] = {}
    while n < steps:
        if done:
            t0 = time.perf_counter()
            env.phase_s = None
            obs, _ = env.reset(seed=seed + ep)
            reset_time += time.perf_counter() - t0
            env.phase_s = phases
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
    out = {
        "steps": n,
        "seconds": step_time,
        "steps_per_s": n / step_time,
        "ms_per_step": 1000 * step_time / n,
        "resets": resets,
        "ms_per_reset": 1000 * reset_time / max(resets, 1),
    }
    for k in PHASES:
        out[f"ms_{k}"] = 1000 * phases.get(k, 0.0) / n
    out["ms_other"] = out["ms_per_step"] - sum(out[f"ms_{k}"] for k in PHASES)
    return out


def compare_env_speed(steps: int = 200, task: str = "occluded_marker", seed: int = 0, rounds: int = 3) -> dict:
    """Reference (speed-ups off) and current simulator timed interleaved in this process, `rounds` times
    each on the same seeds, so a varying machine load falls on both alike. Returns ``{"current": ...,
    "reference": ...}`` (each the benchmark_env keys, summed over the rounds) and ``"speedup"``
    (reference seconds per step / current seconds per step)."""
    tot = {"current": [], "reference": []}
    for _ in range(rounds):
        for name in ("reference", "current"):
            tot[name].append(benchmark_env(steps, task, seed, reference=(name == "reference")))
    out = {}
    for name, runs in tot.items():
        n = sum(r["steps"] for r in runs)
        s = sum(r["seconds"] for r in runs)
        merged = {"steps": n, "seconds": s, "steps_per_s": n / s, "ms_per_step": 1000 * s / n,
                  "resets": sum(r["resets"] for r in runs),
                  "ms_per_reset": sum(r["ms_per_reset"] * r["resets"] for r in runs) / max(sum(r["resets"] for r in runs), 1)}
        for k in PHASES + ("other",):
            merged[f"ms_{k}"] = sum(r[f"ms_{k}"] * r["steps"] for r in runs) / n
        out[name] = merged
    out["speedup"] = out["reference"]["ms_per_step"] / out["current"]["ms_per_step"]
    return out
