"""Using consensus from Python, without the CLI: load a manifest, run it in the simulator, and look at
the consensus weights the policy used.

    python examples/python_api.py policy.json
"""

import sys

import numpy as np
import torch

from consensus_cli.policy.composed import ComposedPolicy
from consensus_cli.sim import make_env

policy = ComposedPolicy.from_manifest(sys.argv[1] if len(sys.argv) > 1 else "policy.json")
env = make_env(policy.task or "occluded_marker")

obs, info = env.reset(seed=1000)
policy.reset(seed=0)
for t in range(env.unwrapped.max_steps):
    action = policy.act({k: obs[k] for k in policy.obs_keys})  # samples a chunk when the queue is empty
    if policy.last_info.get("new_chunk"):
        print(f"t={t:3d} consensus weights {policy.last_info['weights']}")
    obs, reward, terminated, truncated, info = env.step(action)
    if terminated or truncated:
        break
print("success:", info["success"], "after", info["sim_time_s"], "s")

# One chunk from an explicit observation history, with its weights, reproducible by seed
history = {k: np.stack([obs[k]] * policy.n_obs_steps) for k in policy.obs_keys}
chunk = policy.predict_chunk(history, generator=torch.Generator().manual_seed(0))
print("chunk", chunk.actions.shape, "weights per expert", chunk.weights[0])

# A failed sensor: drop its expert, the remaining weights renormalize
policy.set_failed(["tactile"])
print(policy.predict_chunk(history).info)
