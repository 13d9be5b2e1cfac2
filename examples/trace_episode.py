"""Trace one episode, step by step: where the TCP is, how wide the fingers are, what the policy commands
and what the pads feel. The quickest way to see *how* a policy fails (closing in mid-air, skipping a
descent, drifting off the object) before spending rollouts on it.

    python examples/trace_episode.py policy.json --seed 1000            # a manifest or an expert file
    python examples/trace_episode.py scripted --task puzzle --seed 1000  # the demonstrations' expert
    python examples/trace_episode.py rgb.st --seed 1000 --every 1 --steps 60
"""

from __future__ import annotations

import argparse

from consensus_cli.data.keys import ROBOT_STATE_LAYOUT
from consensus_cli.sim import make_env
from consensus_cli.sim.registry import scripted_expert


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy", help="manifest (.json), expert file (.st) or 'scripted'")
    ap.add_argument("--task", default=None, help="task (default: the policy's own)")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--every", type=int, default=4, help="print every n-th control step")
    ap.add_argument("--steps", type=int, default=0, help="stop after this many steps (0: the episode's limit)")
    args = ap.parse_args()

    if args.policy == "scripted":
        if not args.task:
            ap.error("'scripted' needs --task")
        policy, keys = None, None
        task = args.task
    else:
        from consensus_cli.policy.composed import load_policy

        policy = load_policy(args.policy)
        keys = policy.obs_keys
        task = args.task or policy.task
    env = make_env(task)
    obs, info = env.reset(seed=args.seed)
    if policy is None:
        expert = scripted_expert(task)
        expert.attach_env(env)
        expert.reset()
    else:
        policy.reset(seed=0)
    pos, width = slice(*ROBOT_STATE_LAYOUT["ee_pos"]), ROBOT_STATE_LAYOUT["gripper_width"][0]
    limit = args.steps or env.unwrapped.max_steps
    print("step  phase       tcp x, y, z (m)          width  cmd z  grip  pads  sub-tasks so far")
    reached: list[str] = []
    for t in range(limit):
        a = expert.act(obs) if policy is None else policy.act({k: obs[k] for k in keys})
        phase = expert.phase if policy is None else ("new chunk" if policy.last_info.get("new_chunk") else "")
        rs = obs["robot_state"]
        pads = sum(float(v.sum()) for k, v in obs.items() if k.startswith("tactile"))
        if t % args.every == 0:
            x, y, z = rs[pos]
            print(f"{t:4d}  {phase:10s}  {x:6.3f} {y:6.3f} {z:6.3f}  {rs[width]:6.3f}  {a[2]:5.3f}  {a[9]:4.2f}"
                  f"  {pads:5.1f}  {', '.join(reached)}")
        obs, _, terminated, truncated, info = env.step(a)
        reached = [k for k in env.unwrapped.task.subtask_keys if info.get(k)]
        if terminated or truncated:
            break
    print(f"success {bool(info.get('success'))} after {t + 1} steps; sub-tasks: {', '.join(reached) or 'none'}")


if __name__ == "__main__":
    main()
