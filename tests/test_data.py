"""Datasets: the robomimic layout round trip, stats, normalization and windowed sampling."""

import hashlib

import h5py
import numpy as np
import pytest
import torch

from consensus_cli.data.dataset import DemoDataset, Episode, sorted_demo_names, write_dataset
from consensus_cli.data.normalize import MinMaxNormalizer
from consensus_cli.data.sampler import WindowSampler
from consensus_cli.data.synthetic import SyntheticConfig, make_synthetic_episodes
from consensus_cli.errors import ConsensusError


def _episode(T, rng, offset=0.0):
    return Episode(obs={"rgb_left": rng.integers(0, 255, (T, 96, 128, 3), dtype=np.uint8),
                        "robot_state": (rng.standard_normal((T, 16)) + offset).astype(np.float32)},
                   actions=np.arange(T * 10, dtype=np.float32).reshape(T, 10),
                   rewards=np.zeros(T, np.float32), dones=np.arange(T) == T - 1,
                   states={"marker_pose": rng.standard_normal((T, 7))}, attrs={"seed": 7})


def test_dataset_write_read_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    eps = [_episode(T, rng) for T in (5, 7, 6)] + [_episode(4, rng) for _ in range(9)]
    path = tmp_path / "d.h5"
    write_dataset(path, eps, task="t", env_args={"a": 1}, valid_fraction=0.25, seed=0)
    with DemoDataset(path) as ds:
        assert ds.task == "t" and ds.env_args == {"a": 1, "type": 2}  # robomimic EnvType.GYM_TYPE added
        assert ds.demo_names[:3] == ["demo_0", "demo_1", "demo_2"] and ds.demo_names[-1] == "demo_11"
        assert sorted(ds.split("train") + ds.split("valid"), key=lambda n: int(n[5:])) == ds.demo_names
        assert len(ds.split("valid")) == 3
        back = ds.read_episode("demo_1", with_states=True)
        assert back.obs["rgb_left"].dtype == np.uint8
        np.testing.assert_array_equal(back.obs["rgb_left"], eps[1].obs["rgb_left"])
        np.testing.assert_array_equal(back.actions, eps[1].actions)
        np.testing.assert_allclose(back.states["marker_pose"], eps[1].states["marker_pose"])
        assert back.attrs == {"seed": 7}
        assert ds.stats["actions"]["max"][0] == max(float(e.actions[:, 0].max()) for e in eps)
        assert "rgb_left" not in ds.stats  # images are not min-max normalized
    with h5py.File(path) as f:
        assert f["data"].attrs["total"] == sum(len(e) for e in eps)
        assert f["data/demo_0"].attrs["num_samples"] == 5


def test_demo_names_sort_numerically():
    assert sorted_demo_names(["demo_10", "demo_2", "demo_1", "mask"]) == ["demo_1", "demo_2", "demo_10"]


def test_write_refuses_nan_and_mismatched_shapes_and_keeps_existing_file(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "d.h5"
    write_dataset(path, [_episode(5, rng), _episode(5, rng)], task="t", env_args={})
    before = path.read_bytes()
    bad = _episode(5, rng)
    bad.actions[2, 3] = np.nan
    with pytest.raises(ConsensusError, match="NaN"):
        write_dataset(path, [_episode(5, rng), bad], task="t", env_args={})
    wrong = _episode(5, rng)
    wrong.obs["robot_state"] = wrong.obs["robot_state"][:, :8]
    with pytest.raises(ConsensusError, match="shape"):
        write_dataset(path, [_episode(5, rng), wrong], task="t", env_args={})
    assert path.read_bytes() == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp")]


def test_minmax_normalizer_maps_to_unit_range_and_centres_constant_dims():
    x = torch.tensor([[0.0, 5.0, 2.0], [10.0, 5.0, 4.0]])
    n = MinMaxNormalizer({"min": x.min(0).values.numpy(), "max": x.max(0).values.numpy(),
                          "mean": x.mean(0).numpy(), "std": x.std(0).numpy()})
    y = n.normalize(x)
    assert torch.allclose(y[:, 0], torch.tensor([-1.0, 1.0])) and torch.allclose(y[:, 2], torch.tensor([-1.0, 1.0]))
    assert torch.all(torch.isfinite(y)) and torch.allclose(y[:, 1], torch.zeros(2))  # constant: centred
    assert torch.allclose(n.unnormalize(y), x)


def test_window_sampler_pads_by_repeating_edge_frames():
    T = 5
    ep = Episode(obs={"robot_state": np.arange(T, dtype=np.float32)[:, None].repeat(16, 1)},
                 actions=np.arange(T, dtype=np.float32)[:, None].repeat(10, 1),
                 rewards=np.zeros(T, np.float32), dones=np.zeros(T, bool))
    s = WindowSampler([ep], ["robot_state"], horizon=4, n_obs_steps=2, n_action_steps=2)
    b = s.batch(np.array([0, len(s) - 1]))
    assert b["obs"]["robot_state"][0, :, 0].tolist() == [0, 0]  # history padded with the first frame
    assert b["action"][0, :, 0].tolist() == [0, 0, 1, 2]
    # by default the last frame is a current step too: its future is the last action repeated
    assert b["obs"]["robot_state"][1, :, 0].tolist() == [3, 4]
    assert b["action"][1, :, 0].tolist() == [3, 4, 4, 4]
    dp = WindowSampler([ep], ["robot_state"], horizon=4, n_obs_steps=2, n_action_steps=2, pad_after=1)
    assert dp.sample_start.tolist()[-1] == T - 4 + 1  # Diffusion Policy's padding: n_action_steps - 1
    assert dp.batch(np.array([len(dp) - 1]))["action"][0, :, 0].tolist() == [2, 3, 4, 4]
    with pytest.raises(ConsensusError, match="impossible window"):
        WindowSampler([ep], ["robot_state"], horizon=4, n_obs_steps=5)
    with pytest.raises(ConsensusError, match="pad_after"):
        WindowSampler([ep], ["robot_state"], horizon=4, n_obs_steps=2, n_action_steps=2, pad_after=3)


def test_window_sampler_makes_every_frame_a_current_step_once():
    """Demos that end at success must still teach what follows the last decision (e.g. lift once the marker is felt)."""
    lengths = [3, 9, 20]
    eps = [Episode(obs={"robot_state": np.arange(T, dtype=np.float32)[:, None].repeat(16, 1)},
                   actions=np.zeros((T, 10), np.float32), rewards=np.zeros(T, np.float32), dones=np.zeros(T, bool))
           for T in lengths]
    s = WindowSampler(eps, ["robot_state"], horizon=16, n_obs_steps=2, n_action_steps=8)
    current = s.batch(np.arange(len(s)))["obs"]["robot_state"][:, -1, 0]
    expected = np.concatenate([np.arange(T) for T in lengths])
    assert len(s) == sum(lengths) and current.tolist() == expected.tolist()


def test_window_sampler_keeps_images_uint8():
    eps = make_synthetic_episodes(SyntheticConfig(sources={"rgb_left": "a"}, n_demos=2, length=10))
    b = WindowSampler(eps, ["rgb_left", "robot_state"]).batch(np.arange(3))
    assert b["obs"]["rgb_left"].dtype == np.uint8 and b["obs"]["rgb_left"].shape == (3, 2, 96, 128, 3)


def test_synthetic_modalities_carry_their_latent():
    cfg = SyntheticConfig(sources={"features_a": "a", "tactile_left": "b", "rgb_left": "a", "pointcloud": "b"},
                          n_demos=40, length=10)
    eps = make_synthetic_episodes(cfg, seed=1)
    za = np.concatenate([e.states["latent_a"] for e in eps])
    zb = np.concatenate([e.states["latent_b"] for e in eps])
    tac_peak = np.concatenate([e.obs["tactile_left"].sum(1).argmax(-1) for e in eps]).astype(float)
    assert np.corrcoef(tac_peak, zb)[0, 1] > 0.95
    assert abs(np.corrcoef(tac_peak, za)[0, 1]) < 0.5
    rgb_col = np.concatenate([(e.obs["rgb_left"][..., 0] > 150).argmax(-1).max(-1) for e in eps]).astype(float)
    assert np.corrcoef(rgb_col, za)[0, 1] > 0.95
    pc_x = np.concatenate([e.obs["pointcloud"][:, :32, 0].mean(1) for e in eps])
    assert np.corrcoef(pc_x, zb)[0, 1] > 0.95
    # split mode: the first half of the action is a function of z_a only
    a = np.concatenate([e.actions for e in eps])
    assert np.corrcoef(a[:, 0], za)[0, 1] > 0.9 and abs(np.corrcoef(a[:, 0], zb)[0, 1]) < 0.5


def _rendered_like(T, rng):
    """Frames with a rendered camera's shading (gradients, a lit disc moving about): long, varied matches."""
    y, x = np.mgrid[0:96, 0:128]
    frames = []
    for cx, cy in zip(rng.uniform(20, 108, T), rng.uniform(20, 76, T)):
        r = np.hypot(x - cx, y - cy)
        frames.append(np.stack([(y * 1.3 + x * 0.4) % 256, 120 + 60 * np.cos(r / 9.0), np.clip(255 - 3 * r, 0, 255)], -1))
    return np.stack(frames).astype(np.uint8)


def test_the_same_episodes_give_the_same_file_bytes_every_time(tmp_path):
    # LZF, once the images' filter, compresses through an uninitialized hash table: the same frames written
    # twice in one process came out as different (valid) bytes, so same-seed collections differed by bytes
    rng = np.random.default_rng(0)
    eps = [_episode(60, rng) for _ in range(5)]
    for ep in eps:
        ep.obs["rgb_left"] = _rendered_like(len(ep), rng)
    digests = []
    for i in range(3):
        write_dataset(tmp_path / f"d{i}.h5", eps, task="t", env_args={}, valid_fraction=0.2)
        digests.append(hashlib.sha256((tmp_path / f"d{i}.h5").read_bytes()).hexdigest())
    assert len(set(digests)) == 1, digests
