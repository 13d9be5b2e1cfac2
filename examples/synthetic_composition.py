"""Composition on synthetic data, end to end, printing the numbers the tests check:

- split data (features_a knows action[:5], features_b knows action[5:]): action error of each expert
  alone and of the 0.5/0.5 composition;
- the learned router's weights on regime data (A informative in regime 0, B in regime 1).

    python examples/synthetic_composition.py [--steps 800] [--out synth]
"""

import argparse
from pathlib import Path

import numpy as np
import torch

from consensus_cli.data.dataset import DemoDataset
from consensus_cli.data.sampler import WindowSampler
from consensus_cli.data.synthetic import SyntheticConfig, write_synthetic
from consensus_cli.diffusion import SamplerConfig
from consensus_cli.policy.composed import ComposedPolicy
from consensus_cli.policy.expert_file import load_expert
from consensus_cli.training.train_composed import train_router
from consensus_cli.training.train_expert import train_expert
from consensus_cli.training.trainer import TrainConfig

p = argparse.ArgumentParser()
p.add_argument("--steps", type=int, default=800)
p.add_argument("--size", default="tiny")
p.add_argument("--out", type=Path, default=Path("synth"))
p.add_argument("--router-steps", type=int, default=300)
p.add_argument("--windows", type=int, default=96, help="validation windows the numbers average over")
args = p.parse_args()
args.out.mkdir(parents=True, exist_ok=True)


def valid_batch(path, seed=2):
    n = args.windows
    with DemoDataset(path) as ds:
        s = WindowSampler(ds.read_episodes("valid") + ds.read_episodes("train")[:4], ds.obs_keys)
    return s.batch(np.random.default_rng(seed).choice(len(s), n, replace=False))


def experts_for(mode, seed):
    data = args.out / f"{mode}.h5"
    write_synthetic(data, SyntheticConfig(sources={"features_a": "a", "features_b": "b"}, mode=mode,
                                          n_demos=48, length=32), seed=seed)
    paths = []
    for n in "ab":
        paths.append(args.out / f"{mode}_{n}.st")
        train_expert(data, "features", paths[-1], size=args.size, obs_keys=[f"features_{n}"], num_subpolicies=1,
                     train_cfg=TrainConfig(steps=args.steps, batch_size=32, lr=1e-3), show_progress=False)
    return data, paths


data, paths = experts_for("split", 0)
b = valid_batch(data)
files = [load_expert(q) for q in paths]
ddpm = SamplerConfig("ddpm")
for name, pol in [("features_a alone", ComposedPolicy(files[:1], weights=[1.0], sampler=ddpm)),
                  ("features_b alone", ComposedPolicy(files[1:], weights=[1.0], sampler=ddpm)),
                  ("composed 0.5/0.5", ComposedPolicy(files, weights=[0.5, 0.5], sampler=ddpm))]:
    a = pol.predict_chunk(b["obs"], generator=torch.Generator().manual_seed(0)).actions
    print(f"split  {name:18s} action MSE {((a - b['action']) ** 2).mean():.4f}")

data, paths = experts_for("regime", 1)
experts, router, _ = train_router(paths, data, args.out / "regime.router.st",
                                  train_cfg=TrainConfig(steps=args.router_steps, batch_size=32, lr=3e-3), show_progress=False)
b = valid_batch(data, seed=3)
res = ComposedPolicy(experts, router=router).predict_chunk(b["obs"], generator=torch.Generator().manual_seed(0))
r1 = b["obs"]["robot_state"][:, -1, 0] > 0
print(f"regime 0 (A informative): mean weights A {res.weights[~r1, 0].mean():.3f}  B {res.weights[~r1, 1].mean():.3f}")
print(f"regime 1 (B informative): mean weights A {res.weights[r1, 0].mean():.3f}  B {res.weights[r1, 1].mean():.3f}")
