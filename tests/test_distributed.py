"""Data-parallel training: `torchrun --nproc-per-node 2 -m consensus_cli train-expert` (gloo, 2 CPU processes) trains
as one process does at the same global batch (the same loss curve, the same weights up to float rounding), rank 0
alone writes, and --resume under torchrun continues as one process's resume does; the rank-sharded loss is the
one-process loss, split rows weighted by their share."""

import os
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch

from consensus_cli.data.synthetic import SyntheticConfig, write_synthetic
from consensus_cli.policy.checkpoint import EXPERT_KIND, ROUTER_KIND, TRAIN_STATE_KIND, load_tensors

BATCH, LR = 16, 3e-4


@pytest.fixture(scope="module")
def ddp_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("ddp") / "demos.h5"
    write_synthetic(path, SyntheticConfig(sources={"features_a": "a", "features_b": "b"}, mode="split",
                                          n_demos=12, length=24), seed=0)
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun(*args, nproc=2, cwd=None):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for var in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(var, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", str(nproc), "--master-addr", "127.0.0.1",
           "--master-port", str(_free_port()), "-m", "consensus_cli", *map(str, args)]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    return res


def expert_args(data, out, steps, *extra):
    return ("train-expert", "--modality", "features", "--obs-keys", "features_a", "--data", data, "--out", out,
            "--size", "tiny", "--steps", steps, "--batch-size", BATCH, "--lr", LR, "--device", "cpu", "--quiet", *extra)


def one_process(data, out, steps, resume=False):
    from consensus_cli.training.train_expert import train_expert
    from consensus_cli.training.trainer import TrainConfig

    torch.set_num_threads(1)
    try:
        train_expert(data, "features", out, size="tiny", obs_keys=["features_a"], resume=resume, show_progress=False,
                     train_cfg=TrainConfig(steps=steps, batch_size=BATCH, lr=LR, seed=0))
    finally:
        torch.set_num_threads(2)


def weight_difference(a, b) -> tuple[float, float]:
    """(max |a - b| over every weight of two expert files, the fraction of weights more than 1e-6 apart)."""
    ta, _ = load_tensors(a, EXPERT_KIND)
    tb, _ = load_tensors(b, EXPERT_KIND)
    assert ta.keys() == tb.keys()
    d = torch.cat([(ta[k].double() - tb[k].double()).abs().flatten() for k in ta])
    return float(d.max()), float((d > 1e-6).double().mean())


def loss_curve(path) -> list[tuple]:
    _, meta = load_tensors(str(path) + ".state", TRAIN_STATE_KIND)
    return [(h["step"], h["train_loss"], h["val_loss"]) for h in meta["history"]]


def assert_same_training(one, two):
    c1, c2 = loss_curve(one), loss_curve(two)
    assert [s for s, _, _ in c1] == [s for s, _, _ in c2]
    for (s, t1, v1), (_, t2, v2) in zip(c1, c2):
        assert (t1 is None) == (t2 is None) and (t1 is None or abs(t1 - t2) <= 1e-5 * abs(t1)), (s, t1, t2)
        assert abs(v1 - v2) <= 1e-5 * abs(v1), (s, v1, v2)
    worst, frac = weight_difference(one, two)
    # Adam moves a weight by about lr per step whatever its gradient's size, so a gradient within rounding of
    # zero can go either way: a handful of weights may differ by up to a step; all but a few agree to 1e-6
    assert worst < 2 * LR and frac < 1e-3, (worst, frac)
    print(f"DDP vs one process: max weight difference {worst:.2e}, fraction of weights > 1e-6 apart {frac:.1e}; "
          f"loss curves {c1} vs {c2}")


def test_two_processes_train_as_one_and_resume_as_one(ddp_data, tmp_path):
    one_process(ddp_data, tmp_path / "one.st", 6)
    res = torchrun(*expert_args(ddp_data, tmp_path / "two.st", 6))
    assert_same_training(tmp_path / "one.st", tmp_path / "two.st")
    # rank 0 alone writes and reports: one 'wrote' line, the expert and its state, no temporary files left
    assert res.stdout.count("wrote ") == 1 and "x 2 processes" in " ".join(res.stdout.split()), res.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one.st", "one.st.loss.png", "one.st.state", "one.st.tb", "two.st", "two.st.loss.png", "two.st.state", "two.st.tb"]
    # --resume under torchrun with more --steps continues as a one-process resume does
    one_process(ddp_data, tmp_path / "one.st", 10, resume=True)
    torchrun(*expert_args(ddp_data, tmp_path / "two.st", 10, "--resume"))
    assert loss_curve(tmp_path / "two.st")[-1][0] == 10
    assert_same_training(tmp_path / "one.st", tmp_path / "two.st")


@pytest.fixture(scope="module")
def ddp_camera_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("ddpcam") / "cams.h5"
    write_synthetic(path, SyntheticConfig(sources={"rgb_left": "a", "rgb_right": "b", "tactile_left": "b"},
                                          n_demos=6, length=12, image_shape=(24, 32, 3)), seed=0)
    return path


@pytest.mark.parametrize("modality, augment", [("rgb", ("--camera-dropout", 0.5)), ("tactile", ("--tactile-noise", 0.3))])
def test_random_crops_and_augmentation_train_under_torchrun_as_one_process(ddp_camera_data, tmp_path, modality, augment):
    """Every rank draws the crops, the dropped cameras and the pad noise for the whole global batch from the same
    stream and keeps its rows: two processes train an image (or noisy tactile) expert as one does."""
    from consensus_cli.training.train_expert import train_expert
    from consensus_cli.training.trainer import TrainConfig

    torch.set_num_threads(1)
    try:
        train_expert(ddp_camera_data, modality, tmp_path / "one.st", size="tiny", show_progress=False,
                     train_cfg=TrainConfig(steps=4, batch_size=BATCH, lr=LR, seed=0), **{augment[0][2:].replace("-", "_"): augment[1]})
    finally:
        torch.set_num_threads(2)
    torchrun("train-expert", "--modality", modality, "--data", ddp_camera_data, "--out", tmp_path / "two.st",
             "--size", "tiny", "--steps", 4, "--batch-size", BATCH, "--lr", LR, "--device", "cpu", "--quiet", *augment)
    assert_same_training(tmp_path / "one.st", tmp_path / "two.st")


def test_joint_training_under_torchrun_matches_one_process(ddp_data, tmp_path):
    from consensus_cli.training.train_composed import train_joint
    from consensus_cli.training.trainer import TrainConfig

    mods = ["features:features_a", "features:features_b"]
    torch.set_num_threads(1)
    try:
        train_joint(ddp_data, mods, tmp_path / "one", size="tiny", num_subpolicies=1, show_progress=False,
                    train_cfg=TrainConfig(steps=4, batch_size=BATCH, lr=LR, seed=0))
    finally:
        torch.set_num_threads(2)
    res = torchrun("train", "--modalities", ",".join(mods), "--data", ddp_data, "--out-dir", tmp_path / "two",
                   "--size", "tiny", "-K", "1", "--steps", 4, "--batch-size", BATCH, "--lr", LR, "--device", "cpu",
                   "--quiet")
    assert res.stdout.count("wrote ") == 1, res.stdout
    for name in ("features_a.st", "features_b.st", "policy.router.st"):
        ta, _ = load_tensors(tmp_path / "one" / name, ROUTER_KIND if "router" in name else EXPERT_KIND)
        tb, _ = load_tensors(tmp_path / "two" / name, ROUTER_KIND if "router" in name else EXPERT_KIND)
        worst = max(float((ta[k].double() - tb[k].double()).abs().max()) for k in ta)
        assert worst < 2 * LR, (name, worst)
    c1, c2 = loss_curve(tmp_path / "one" / "train"), loss_curve(tmp_path / "two" / "train")
    assert np.allclose([v for _, _, v in c1], [v for _, _, v in c2], rtol=1e-5)


def test_sharded_loss_is_the_one_process_loss(split_data):
    """The rows of a global batch split unevenly over 'ranks', each loss weighted by its share of the rows
    (as the trainer weights it under DDP): the averaged gradient is the full batch's; a whole-batch shard
    draws and computes exactly what ModalityExpert.loss does."""
    from conftest import latent_batch

    from consensus_cli.data.dataset import DemoDataset
    from consensus_cli.diffusion import NoiseSchedule
    from consensus_cli.policy.config import ExpertConfig
    from consensus_cli.policy.expert import ModalityExpert, to_tensors
    from consensus_cli.training.distributed import World
    from consensus_cli.training.train_expert import sharded_expert_loss
    from consensus_cli.training.trainer import Shard

    b = latent_batch(split_data, 5)
    obs, act = to_tensors(b["obs"]), torch.from_numpy(b["action"])
    cfg = ExpertConfig.with_size("tiny", modality="features", obs_keys=["features_a"], num_subpolicies=2)
    with DemoDataset(split_data) as ds:
        shapes, stats = dict(ds.obs_shapes), dict(ds.stats)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        expert = ModalityExpert(cfg, shapes, stats, NoiseSchedule())

    def grads(fn):
        expert.zero_grad()
        loss = fn()
        loss.backward()
        return loss.detach(), torch.cat([p.grad.flatten() for p in expert.parameters() if p.grad is not None])

    full, g_full = grads(lambda: expert.loss(obs, act, torch.Generator().manual_seed(3), draws=2)[0])
    whole, g_whole = grads(lambda: sharded_expert_loss(expert, obs, act, torch.Generator().manual_seed(3), 2,
                                                       Shard(0, 5, 5))[0])
    assert torch.equal(full, whole) and torch.equal(g_full, g_whole)
    parts, g_sum = [], 0
    for rank in range(2):
        start, stop = World(rank=rank, size=2).rows(5)
        sh = Shard(start, stop, 5)
        rows = {k: v[start:stop] for k, v in obs.items()}
        loss, g = grads(lambda: sharded_expert_loss(expert, rows, act[start:stop], torch.Generator().manual_seed(3),
                                                    2, sh)[0] * ((stop - start) * 2 / 5))
        parts.append(loss)
        g_sum = g_sum + g / 2  # what DDP's all-reduce averages
    assert [World(rank=r, size=2).rows(5) for r in range(2)] == [(0, 3), (3, 5)]
    assert torch.allclose(sum(parts) / 2, full, rtol=1e-5)
    assert torch.allclose(g_sum, g_full, rtol=1e-4, atol=1e-6)
