"""Shared fixtures: small synthetic datasets and tiny experts trained once per test session."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from consensus_cli.data.synthetic import SyntheticConfig, write_synthetic
from consensus_cli.training.train_expert import train_expert
from consensus_cli.training.trainer import TrainConfig

torch.set_num_threads(2)


@pytest.fixture(scope="session")
def split_data(tmp_path_factory):
    """features_a knows action[:5], features_b knows action[5:]."""
    path = tmp_path_factory.mktemp("data") / "split.h5"
    write_synthetic(path, SyntheticConfig(sources={"features_a": "a", "features_b": "b"}, mode="split",
                                          n_demos=48, length=32), seed=0)
    return path


@pytest.fixture(scope="session")
def two_camera_data(tmp_path_factory):
    """Two small cameras and a tactile pad, 4 short demos: for camera dropout."""
    path = tmp_path_factory.mktemp("cams") / "cams.h5"
    write_synthetic(path, SyntheticConfig(sources={"rgb_left": "a", "rgb_right": "b", "tactile_left": "b"},
                                          n_demos=4, length=12, image_shape=(24, 32, 3)), seed=0)
    return path


@pytest.fixture(scope="session")
def trained_split_experts(split_data, tmp_path_factory):
    """Tiny experts on features_a and features_b, trained a few hundred steps."""
    d = tmp_path_factory.mktemp("experts")
    out = {}
    for name in ("a", "b"):
        path = d / f"{name}.st"
        expert, result = train_expert(split_data, "features", path, size="tiny", obs_keys=[f"features_{name}"],
                                      num_subpolicies=1,
                                      train_cfg=TrainConfig(steps=800, batch_size=32, lr=1e-3, seed=0),
                                      show_progress=False)
        out[name] = (path, expert, result)
    return out


def latent_batch(data_path, n: int = 64, seed: int = 0):
    """A batch of observation histories with the true actions, from the valid split."""
    from consensus_cli.data.dataset import DemoDataset
    from consensus_cli.data.sampler import WindowSampler

    with DemoDataset(data_path) as ds:
        eps = ds.read_episodes("valid") + ds.read_episodes("train")[:4]
        s = WindowSampler(eps, ds.obs_keys)
    idx = np.random.default_rng(seed).choice(len(s), n, replace=False)
    return s.batch(idx)


def run_expert_until(env, expert, obs, phase: str, max_steps: int = 120):
    """Step a scripted expert until it enters `phase` (or the episode ends); returns (obs, info)."""
    for _ in range(max_steps):
        obs, _, term, trunc, info = env.step(expert.act(obs))
        if expert.phase == phase or term or trunc:
            return obs, info
    raise AssertionError(f"the expert never reached phase {phase!r} (now {expert.phase!r})")


@pytest.fixture
def one_thread():
    """Training and rollouts single-threaded: the 2 shared cores are busy enough."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def one_line_error(res, pattern):
    """A CLI result that failed with exactly one line, 'error: ...', containing ``pattern``."""
    assert res.exit_code != 0
    lines = [line for line in res.output.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), res.output
    assert pattern in lines[0], lines[0]


def rewrite_meta(src, dst, edit=None, tensors=None):
    """Copy the safetensors file ``src`` to ``dst`` with its consensus metadata changed in place by
    ``edit(meta)`` and/or its tensors by ``tensors(dict)``."""
    import json

    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(src), framework="pt") as f:
        meta = json.loads(f.metadata()["consensus"])
        ts = {k: f.get_tensor(k) for k in f.keys()}
    if edit is not None:
        edit(meta)
    if tensors is not None:
        tensors(ts)
    save_file(ts, str(dst), metadata={"consensus": json.dumps(meta)})
    return dst


def write_tiny_experts(d):
    """demos.h5 and a.st, b.st (tiny features experts, seeded, not trained) in the folder d; their ExpertFiles."""
    from consensus_cli.data.dataset import DemoDataset
    from consensus_cli.diffusion import NoiseSchedule
    from consensus_cli.policy.config import ExpertConfig
    from consensus_cli.policy.expert import ModalityExpert
    from consensus_cli.policy.expert_file import load_expert, save_expert

    data = d / "demos.h5"
    write_synthetic(data, SyntheticConfig(sources={"features_a": "a", "features_b": "b"}, n_demos=6, length=20), seed=0)
    torch.manual_seed(0)
    out = []
    with DemoDataset(data) as ds:
        for name in ("a", "b"):
            keys = [f"features_{name}", "robot_state"]
            cfg = ExpertConfig.with_size("tiny", modality="features", obs_keys=keys[:1], num_subpolicies=1)
            expert = ModalityExpert(cfg, {k: ds.obs_shapes[k] for k in keys}, dict(ds.stats), NoiseSchedule())
            save_expert(d / f"{name}.st", expert, {"dataset": data.name, "task": ds.task,
                                                   "collection_seeds": list(ds.collection_seeds)})
            out.append(load_expert(d / f"{name}.st"))
    return out
