"""Using consensus from Python, without the CLI: load a manifest, drive the simulator step by step while watching
the consensus weights, recompose the same experts with other manual weights, and evaluate with `rollout`.

    python examples/python_api.py policy.json [--max-steps 40]

(The top level also has `consensus_cli.train_expert(data, "tactile", "tac.st", train_cfg=TrainConfig(...))`.)
"""

import argparse
from pathlib import Path

import numpy as np
import torch

import consensus_cli

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("policy", nargs="?", default="policy.json", help="a manifest (consensus compose)")
parser.add_argument("--max-steps", type=int, default=None, help="control steps per episode [default: the task's]")
args = parser.parse_args()

policy = consensus_cli.load_policy(args.policy)
env = consensus_cli.make_env(policy.task or "occluded_marker")
steps = args.max_steps or env.unwrapped.max_steps

# 1. One episode by hand: act() samples a chunk whenever its queue of actions runs empty
obs, info = env.reset(seed=1000)
policy.reset(seed=0)
for t in range(steps):
    action = policy.act({k: obs[k] for k in policy.obs_keys})
    if policy.last_info.get("new_chunk"):
        print(f"t={t:3d} consensus weights {policy.last_info['weights']}")
    obs, reward, terminated, truncated, info = env.step(action)
    if terminated or truncated:
        break
print("success:", info["success"], "after", info["sim_time_s"], "s")

# 2. One chunk from an explicit observation history, reproducible by seed
history = {k: np.stack([obs[k]] * policy.n_obs_steps) for k in policy.obs_keys}
chunk = policy.predict_chunk(history, generator=torch.Generator().manual_seed(0))
print("chunk", tuple(chunk.actions.shape), "weights per expert", chunk.weights[0])

# 3. A failed sensor: drop its expert, the remaining weights renormalize
policy.set_failed([policy.modalities[-1]])
print(policy.predict_chunk(history).info)
policy.set_failed([])

# 4. Recompose the same expert files with other manual weights (a new manifest; the .st files are untouched)
files = [ef.path for ef in policy.expert_files]
weights = [0.7] + [0.3 / (len(files) - 1)] * (len(files) - 1) if len(files) > 1 else [1.0]
out = Path(args.policy).with_name("reweighted.json")
done = consensus_cli.compose(files, out, weights=weights)
print(f"wrote {done.manifest}: {done.describe()}")

# 5. Evaluate it as `consensus rollout` does (seeds 1000.., the task's scene, optionally a shorter time limit)
limit = None if args.max_steps is None else args.max_steps * env.unwrapped.sim.control_dt_s
summary = consensus_cli.rollout(out, episodes=1, seed=1000, time_limit_s=limit)
result = summary.to_dict()
print(f"rollout success rate {result['success_rate']:.2f} over {result['episodes']} episode(s), "
      f"mean completion time {result['mean_completion_time_s']:.1f} s")
