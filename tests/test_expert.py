"""A tiny expert learns from synthetic data, saves, loads and samples reproducibly."""

import numpy as np
import pytest
import torch

from consensus_cli.diffusion import SamplerConfig

from conftest import latent_batch
from consensus_cli.policy.composed import ComposedPolicy
from consensus_cli.policy.expert_file import load_expert


def test_tiny_expert_lowers_validation_loss(trained_split_experts):
    _, _, result = trained_split_experts["a"]
    untrained, last = result.history[0]["val_loss"], result.history[-1]["val_loss"]
    assert result.history[0]["step"] == 0
    assert last < 0.6 * untrained, result.history


def test_expert_actions_depend_on_the_observation_as_the_data_says(trained_split_experts, split_data):
    """features_a reveals z_a, which sets action[:5]; action[5:] is beyond what it sees."""
    path, _, _ = trained_split_experts["a"]
    policy = ComposedPolicy.from_expert_file(path, sampler=SamplerConfig("ddpm"))
    b = latent_batch(split_data, 96)
    res = policy.predict_chunk(b["obs"], generator=torch.Generator().manual_seed(0))
    err = ((res.actions - b["action"]) ** 2).mean((0, 1))
    assert err[:5].mean() < 0.6 * err[5:].mean()  # it predicts what its modality knows, and only that
    corr_known = np.mean([np.corrcoef(res.actions[:, 0, d], b["action"][:, 0, d])[0, 1] for d in range(5)])
    corr_unknown = np.mean([np.corrcoef(res.actions[:, 0, d], b["action"][:, 0, d])[0, 1] for d in range(5, 10)])
    assert corr_known > 0.4 and abs(corr_unknown) < 0.25, (corr_known, corr_unknown)
    # the same expert, fed another episode's observation, predicts that episode's action
    b = latent_batch(split_data, 32, seed=1)
    shuffled = {k: v[::-1].copy() for k, v in b["obs"].items()}
    res = policy.predict_chunk(shuffled, generator=torch.Generator().manual_seed(0))
    assert ((res.actions[:, :, :5] - b["action"][::-1, :, :5]) ** 2).mean() < ((res.actions[:, :, :5] - b["action"][:, :, :5]) ** 2).mean()


def test_saved_expert_reloads_and_samples_the_same_chunk_bit_for_bit(trained_split_experts, split_data):
    path, expert, _ = trained_split_experts["a"]
    again = load_expert(path).expert
    for (k1, v1), (k2, v2) in zip(expert.state_dict().items(), again.state_dict().items()):
        assert k1 == k2 and torch.equal(v1, v2)
    b = latent_batch(split_data, 8)
    p1, p2 = ComposedPolicy.from_expert_file(path), ComposedPolicy.from_expert_file(path)
    a1 = p1.predict_chunk(b["obs"], generator=torch.Generator().manual_seed(3)).actions
    a2 = p2.predict_chunk(b["obs"], generator=torch.Generator().manual_seed(3)).actions
    a3 = p2.predict_chunk(b["obs"], generator=torch.Generator().manual_seed(4)).actions
    assert np.array_equal(a1, a2) and not np.array_equal(a1, a3)


def test_single_expert_is_a_complete_policy_with_queues(trained_split_experts, split_data):
    path, _, _ = trained_split_experts["a"]
    policy = ComposedPolicy.from_expert_file(path)
    b = latent_batch(split_data, 1)
    step_obs = {k: v[0, -1] for k, v in b["obs"].items()}
    policy.reset(seed=0)
    actions, new_chunk = [], []
    for _ in range(10):
        actions.append(policy.act(step_obs))
        new_chunk.append(policy.last_info["new_chunk"])
    assert all(a.shape == (10,) for a in actions)
    assert [i for i, n in enumerate(new_chunk) if n] == [0, 8]  # a chunk every n_action_steps = 8 actions
    policy.reset(seed=0)
    assert np.array_equal(np.stack(actions), np.stack([policy.act(step_obs) for _ in range(10)]))


def test_training_is_deterministic_on_cpu(split_data, tmp_path):
    from consensus_cli.training.train_expert import train_expert
    from consensus_cli.training.trainer import TrainConfig

    for name in ("x", "y"):
        train_expert(split_data, "features", tmp_path / f"{name}.st", size="tiny", obs_keys=["features_a"],
                     train_cfg=TrainConfig(steps=15, batch_size=16, seed=5), show_progress=False)
    assert (tmp_path / "x.st").read_bytes() == (tmp_path / "y.st").read_bytes()


def test_resume_continues_to_the_same_weights(split_data, tmp_path):
    from consensus_cli.training.train_expert import train_expert
    from consensus_cli.training.trainer import TrainConfig

    kw = dict(size="tiny", obs_keys=["features_a"], show_progress=False)
    train_expert(split_data, "features", tmp_path / "full.st", train_cfg=TrainConfig(steps=20, batch_size=16, val_every=10), **kw)
    # an interrupted run: the same 20-step plan, stopped after 10 steps
    train_expert(split_data, "features", tmp_path / "part.st",
                 train_cfg=TrainConfig(steps=20, batch_size=16, val_every=10, stop_after=10), **kw)
    train_expert(split_data, "features", tmp_path / "part.st", train_cfg=TrainConfig(steps=20, batch_size=16, val_every=10),
                 resume=True, **kw)
    a, b = load_expert(tmp_path / "full.st").expert, load_expert(tmp_path / "part.st").expert
    for v1, v2 in zip(a.state_dict().values(), b.state_dict().values()):
        assert torch.allclose(v1, v2, atol=1e-6)


def test_state_fields_leave_the_gripper_width_unread(split_data, tmp_path):
    """--state-fields without gripper_width: the file records it, and the width no longer moves the chunk."""
    from consensus_cli.inspect import inspect_path
    from consensus_cli.training.train_expert import train_expert
    from consensus_cli.training.trainer import TrainConfig

    path = tmp_path / "no_width.st"
    train_expert(split_data, "features", path, size="tiny", obs_keys=["features_a"], num_subpolicies=1,
                 state_fields=["ee_pos", "ee_rot6d", "joints"],
                 train_cfg=TrainConfig(steps=20, batch_size=16, seed=0), show_progress=False)
    ef = load_expert(path)
    assert ef.expert.cfg.state_fields == ("ee_pos", "ee_rot6d", "joints")
    assert ef.expert.subpolicies[0].state_encoder.net[0].in_features == 15
    policy = ComposedPolicy.from_expert_file(path)
    b = latent_batch(split_data, 8)
    chunk = lambda obs: policy.predict_chunk(obs, generator=torch.Generator().manual_seed(0)).actions
    base = chunk(b["obs"])
    for dim, moves in ((9, False), (0, True)):  # gripper width: unread; ee x: read
        obs = {k: v.copy() for k, v in b["obs"].items()}
        obs["robot_state"][..., dim] += 0.05
        assert np.array_equal(chunk(obs), base) != moves, dim
    from rich.console import Console
    console = Console(width=200, record=True)
    console.print(inspect_path(path))
    assert "ee_pos, ee_rot6d, joints" in console.export_text()


def test_noise_draws_average_independent_draws_over_one_encoding(trained_split_experts, split_data):
    """loss(draws=2) is the mean of two single-draw losses taken with the draws' own noise and steps."""
    import torch.nn.functional as F

    _, expert, _ = trained_split_experts["a"]
    expert = expert.eval()
    b = latent_batch(split_data, 16)
    obs = {k: torch.from_numpy(v) for k, v in b["obs"].items()}
    actions = torch.from_numpy(b["action"])
    total, per = expert.loss(obs, actions, torch.Generator().manual_seed(7), draws=2)
    g = torch.Generator().manual_seed(7)
    a0 = expert.normalize_actions(actions)
    noises = [torch.randn(a0.shape, generator=g) for _ in range(2)]
    ks = [torch.randint(0, expert.schedule.num_train_steps, (a0.shape[0],), generator=g) for _ in range(2)]
    conds = expert.conditions(expert.normalize_obs(obs))
    want = torch.stack([torch.stack([F.mse_loss(sp(expert.schedule.add_noise(a0, n, k), k, c), n)
                                     for n, k in zip(noises, ks)]).mean() for sp, c in zip(expert.subpolicies, conds)])
    assert torch.allclose(per, want, rtol=1e-5, atol=1e-6)
    single, _ = expert.loss(obs, actions, torch.Generator().manual_seed(7))
    assert not torch.allclose(total, single)  # a second draw changes the estimate


def test_noise_draws_train_and_are_recorded(split_data, tmp_path):
    from consensus_cli.errors import ConsensusError
    from consensus_cli.training.train_expert import train_expert
    from consensus_cli.training.trainer import TrainConfig

    path = tmp_path / "d3.st"
    train_expert(split_data, "features", path, size="tiny", obs_keys=["features_a"], num_subpolicies=1,
                 train_cfg=TrainConfig(steps=5, batch_size=8, seed=0, noise_draws=3), show_progress=False)
    assert load_expert(path).provenance["noise_draws"] == 3
    with pytest.raises(ConsensusError, match="^noise_draws must be >= 1, got 0"):
        TrainConfig(steps=5, noise_draws=0).check()  # the library names its field; the CLI passes its flags
    with pytest.raises(ConsensusError, match="^--noise-draws must be >= 1, got 0"):
        TrainConfig(steps=5, noise_draws=0).check(name=lambda key: "--" + key.replace("_", "-"))


def test_camera_dropout_blacks_out_one_camera_per_window():
    from consensus_cli.data.augment import drop_cameras

    obs = {"rgb_left": torch.full((64, 2, 4, 5, 3), 7, dtype=torch.uint8),
           "rgb_right": torch.full((64, 2, 4, 5, 3), 9, dtype=torch.uint8), "robot_state": torch.ones(64, 2, 3)}
    torch.manual_seed(0)
    out, lost = drop_cameras(obs, ["rgb_left", "rgb_right"], 1.0)
    assert set(lost.tolist()) == {0, 1}  # both cameras are dropped, one per window
    for b, c in enumerate(lost.tolist()):
        gone, kept = ("rgb_left", "rgb_right") if c == 0 else ("rgb_right", "rgb_left")
        assert out[gone][b].eq(0).all() and torch.equal(out[kept][b], obs[kept][b])  # every frame of one camera
    assert out["robot_state"] is obs["robot_state"]
    assert obs["rgb_left"].eq(7).all() and obs["rgb_right"].eq(9).all()  # the caller's batch is untouched
    out, lost = drop_cameras(obs, ["rgb_left", "rgb_right"], 0.25)
    assert 0 < int((lost >= 0).sum()) < 64
    assert drop_cameras(obs, ["rgb_left", "rgb_right"], 0.0)[0] is obs


def test_camera_dropout_trains_is_recorded_and_refuses_what_cannot_apply(two_camera_data, tmp_path):
    from consensus_cli.errors import ConsensusError
    from consensus_cli.training.train_expert import train_expert
    from consensus_cli.training.trainer import TrainConfig

    data = two_camera_data
    cfg = lambda: TrainConfig(steps=3, batch_size=4, seed=0)
    a, b = tmp_path / "a.st", tmp_path / "b.st"
    train_expert(data, "rgb", a, size="tiny", train_cfg=cfg(), camera_dropout=0.5, show_progress=False)
    train_expert(data, "rgb", b, size="tiny", train_cfg=cfg(), camera_dropout=0.5, show_progress=False)
    ea, eb = load_expert(a), load_expert(b)
    assert ea.provenance["camera_dropout"] == 0.5
    assert all(torch.equal(x, y) for x, y in zip(ea.expert.state_dict().values(), eb.expert.state_dict().values()))
    plain = tmp_path / "plain.st"
    train_expert(data, "rgb", plain, size="tiny", train_cfg=cfg(), show_progress=False)
    assert "camera_dropout" not in load_expert(plain).provenance
    assert not all(torch.equal(x, y) for x, y in zip(ea.expert.state_dict().values(),
                                                     load_expert(plain).expert.state_dict().values()))
    with pytest.raises(ConsensusError, match="camera_dropout drops cameras, but modality 'tactile' reads none"):
        train_expert(data, "tactile", tmp_path / "t.st", size="tiny", train_cfg=cfg(), camera_dropout=0.2,
                     show_progress=False)
    with pytest.raises(ConsensusError, match=r"probability in \[0, 1\]"):
        train_expert(data, "rgb", tmp_path / "x.st", size="tiny", train_cfg=cfg(), camera_dropout=1.5,
                     show_progress=False)
    assert not (tmp_path / "t.st").exists() and not (tmp_path / "x.st").exists()


def test_tactile_noise_levels_vary_per_window_and_leave_the_rest_alone():
    from consensus_cli.data.augment import add_tactile_noise

    obs = {"tactile_left": torch.zeros(256, 2, 12, 32), "tactile_right": torch.zeros(256, 2, 12, 32),
           "robot_state": torch.ones(256, 2, 3)}
    torch.manual_seed(0)
    out = add_tactile_noise(obs, ["tactile_left", "tactile_right"], 0.2)
    # clipped to [0, 1] as a pad reads it: on a silent pad the noise is rectified, its spread sqrt((1 - 1/pi)/2) s
    left = out["tactile_left"]
    assert float(left.min()) == 0.0 and float(left.max()) <= 1.0
    assert 0.45 < float(left.eq(0).float().mean()) < 0.55  # half the taxels read zero
    std = left.flatten(1).std(dim=1)  # one noise level per window, the same on both pads
    assert 0 < float(std.min()) < 0.02 and 0.10 < float(std.max()) < 0.14
    torch.testing.assert_close(std, out["tactile_right"].flatten(1).std(dim=1), atol=0.01, rtol=0.05)
    mean = left.flatten(1).mean(dim=1)
    torch.testing.assert_close(mean, std / (torch.pi - 1) ** 0.5, atol=0.004, rtol=0.05)  # mean / sd of max(z, 0)
    pressed = add_tactile_noise({"tactile_left": torch.ones(64, 2, 12, 32)}, ["tactile_left"], 0.2)["tactile_left"]
    assert float(pressed.max()) == 1.0 and float(pressed.min()) < 1.0  # full contact stays in range
    assert out["robot_state"] is obs["robot_state"] and obs["tactile_left"].eq(0).all()  # the caller's batch untouched
    assert add_tactile_noise(obs, ["tactile_left"], 0.0) is obs


def test_tactile_noise_trains_is_recorded_and_refuses_what_cannot_apply(two_camera_data, tmp_path):
    from consensus_cli.errors import ConsensusError
    from consensus_cli.training.train_expert import train_expert
    from consensus_cli.training.trainer import TrainConfig

    data = two_camera_data
    cfg = lambda: TrainConfig(steps=3, batch_size=4, seed=0)
    a, b, plain = tmp_path / "a.st", tmp_path / "b.st", tmp_path / "plain.st"
    for path, sigma in ((a, 0.2), (b, 0.2), (plain, 0.0)):
        train_expert(data, "tactile", path, size="tiny", train_cfg=cfg(), tactile_noise=sigma, show_progress=False)
    ea, eb, ep = load_expert(a), load_expert(b), load_expert(plain)
    assert ea.provenance["tactile_noise"] == 0.2 and "tactile_noise" not in ep.provenance
    assert all(torch.equal(x, y) for x, y in zip(ea.expert.state_dict().values(), eb.expert.state_dict().values()))
    assert not all(torch.equal(x, y) for x, y in zip(ea.expert.state_dict().values(), ep.expert.state_dict().values()))
    with pytest.raises(ConsensusError, match="reads none"):
        train_expert(data, "rgb", tmp_path / "r.st", size="tiny", train_cfg=cfg(), tactile_noise=0.1, show_progress=False)
    with pytest.raises(ConsensusError, match="noise level >= 0"):
        train_expert(data, "tactile", tmp_path / "x.st", size="tiny", train_cfg=cfg(), tactile_noise=float("nan"),
                     show_progress=False)
    assert not (tmp_path / "r.st").exists() and not (tmp_path / "x.st").exists()


@pytest.mark.parametrize("name, raw", [
    ("rgb", np.random.default_rng(0).integers(0, 256, (2, 2, 6, 8, 3), dtype=np.uint8)),
    ("tactile", np.random.default_rng(1).random((2, 2, 12, 32), dtype=np.float32)),
    ("pointcloud", np.random.default_rng(2).normal(0, 0.3, (2, 2, 5, 3)).astype(np.float32)),
])
def test_modality_unnormalize_inverts_normalize(name, raw):
    """The silence gate reads perturbed model inputs back in raw units: unnormalize must invert normalize."""
    from consensus_cli.data.normalize import MinMaxNormalizer
    from consensus_cli.policy.modalities import get_modality

    flat = raw.reshape(-1, raw.shape[-1]).astype(np.float32)
    norm = MinMaxNormalizer({"min": flat.min(0), "max": flat.max(0), "mean": flat.mean(0), "std": flat.std(0)})
    mod = get_modality(name)
    x = torch.from_numpy(raw)
    back = mod.unnormalize(mod.normalize(x, norm), norm)
    assert back.shape == x.shape
    np.testing.assert_allclose(back.numpy(), raw.astype(np.float32), atol=1e-4)


@pytest.mark.parametrize("K, views, want", [(1, "modality", ["fine"]), (2, "modality", ["coarse", "fine"]),
                                            (2, "init", ["fine", "fine"]), (3, "modality", ["coarse", "fine", "coarse"])])
def test_one_sub_policy_and_views_init_read_the_full_resolution_pad(K, views, want):
    """A view that is the whole input: the fusion baselines (K = 1) and the public code's init mode see the full
    12x32 pad, not its 4x4 pooling; K >= 2 with per-modality views keeps coarse and fine."""
    from consensus_cli.policy.config import ExpertConfig
    from consensus_cli.policy.expert import SubPolicy

    cfg = ExpertConfig.with_size("tiny", modality="tactile", obs_keys=["tactile_left"], num_subpolicies=K, views=views)
    shapes = {"tactile_left": (12, 32), "robot_state": (16,)}
    got = [SubPolicy(cfg, shapes, j).views["tactile_left"] for j in range(K)]
    assert got == want
    assert [SubPolicy(cfg, shapes, j).encoders["tactile_left"].pool for j in range(K)] == \
        [4 if v == "coarse" else 1 for v in want]


def test_expert_files_without_a_view_rule_rebuild_the_views_they_were_trained_with(tmp_path):
    """Files written before the rule changed have no view_rule: read as rule 1, their K = 1 tactile expert keeps
    the pooled pad it was trained on."""
    from consensus_cli.policy.config import ExpertConfig

    d = ExpertConfig.with_size("tiny", modality="tactile", obs_keys=["tactile_left"], num_subpolicies=1).to_dict()
    assert d["view_rule"] == 2
    old = {k: v for k, v in d.items() if k != "view_rule"}
    cfg = ExpertConfig.from_dict(old)
    assert cfg.view_rule == 1
    from consensus_cli.policy.expert import SubPolicy

    assert SubPolicy(cfg, {"tactile_left": (12, 32), "robot_state": (16,)}, 0).views["tactile_left"] == "coarse"
    with pytest.raises(Exception, match="view_rule"):
        ExpertConfig(view_rule=3)
