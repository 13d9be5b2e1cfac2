"""Where does a policy head first? For each evaluation seed, sample many first chunks from the initial
observation and compare their heading (TCP xy at the chunk's end, from the start) with the direction to
the first slot the demonstrations probe. A blind expert cannot know that direction; a composition
should follow the expert that can.

    python examples/approach_heading.py runs/marker/policies/rgb_only.json runs/marker/policies/equal.json \
        --seeds 1000-1005 --samples 32
"""

import argparse

import numpy as np
import torch

from consensus_cli.policy.composed import load_policy
from consensus_cli.sim import make_env


def heading_deg(v: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(v[..., 1], v[..., 0]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policies", nargs="+", help="manifests (.json) or expert files (.st)")
    ap.add_argument("--seeds", default="1000-1005", help="first-last evaluation seeds")
    ap.add_argument("--samples", type=int, default=32, help="chunks sampled per seed")
    args = ap.parse_args()
    torch.set_num_threads(1)
    lo, hi = (int(x) for x in args.seeds.split("-"))
    policies = {p: load_policy(p) for p in args.policies}
    env = make_env(next(iter(policies.values())).task or "occluded_marker")
    errors = {p: [] for p in policies}
    for seed in range(lo, hi + 1):
        obs, _ = env.reset(seed=seed)
        u = env.unwrapped
        slot0 = np.asarray(u.task.to_world(u.layout, (u.task.slot_centers()[0], 0.0)))
        start = obs["robot_state"][:2]
        true = float(heading_deg(slot0 - start))
        line = f"seed {seed}: slot 0 at {true:7.1f} deg |"
        for name, pol in policies.items():
            hist = {k: np.stack([np.stack([obs[k]] * pol.n_obs_steps)] * args.samples) for k in pol.obs_keys}
            chunk = pol.predict_chunk(hist, generator=torch.Generator().manual_seed(seed)).actions
            end = chunk[:, pol.n_obs_steps - 1 + pol.n_action_steps - 1, :2] - start
            h = heading_deg(end)
            err = np.abs((h - true + 180.0) % 360.0 - 180.0)
            errors[name].append(float(err.mean()))
            line += f" {name.split('/')[-1]} {h.mean():7.1f} +- {h.std():4.1f} |"
        print(line)
    for name, e in errors.items():
        print(f"{name}: mean heading error {np.mean(e):.1f} deg over {len(e)} seeds")


if __name__ == "__main__":
    main()
