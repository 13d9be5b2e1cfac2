"""The fast encoder path (channels-last image stem, in-place ReLUs, the stem's ReLU after its pool, crops into one
buffer) against the plain per-module path it replaced: same draws, same embeddings, same loss, same gradients;
the parameter names an expert file holds are unchanged; training on images stays deterministic and resumable
with the batch prefetch."""

import numpy as np
import pytest
import torch

from consensus_cli.diffusion import NoiseSchedule
from consensus_cli.networks.encoders import ImageEncoder, TactileEncoder, plain_path, reference_forward
from consensus_cli.policy.config import ExpertConfig
from consensus_cli.policy.expert import ModalityExpert
from consensus_cli.policy.expert_file import load_expert

RGB_SHAPES = {"rgb_left": (24, 32, 3), "rgb_right": (24, 32, 3), "robot_state": (16,)}
TACTILE_SHAPES = {"tactile_left": (12, 32), "tactile_right": (12, 32), "robot_state": (16,)}


def _grads(module):
    return {n: p.grad.clone() for n, p in module.named_parameters() if p.grad is not None}


def _close_grads(a, b, rtol=1e-4):
    assert a.keys() == b.keys()
    scale = max(v.abs().max().item() for v in a.values())
    for n in a:  # relative to the largest gradient: some (a softmax's shift) are zero up to rounding
        assert (a[n] - b[n]).abs().max().item() <= rtol * scale + 1e-7, n


def _run_encoder(enc, x, reference, seed=1):
    torch.manual_seed(seed)
    enc.zero_grad()
    y = reference_forward(enc, x) if reference else enc(x)
    y.square().sum().backward()
    return y.detach(), _grads(enc)


@pytest.mark.parametrize("train", [True, False])
@pytest.mark.parametrize("layout", ["nchw", "hwc_view", "window"])
def test_image_encoder_fast_path_matches_the_plain_one(train, layout):
    torch.manual_seed(0)
    enc = ImageEncoder(3, out_dim=16, crop_shape=(20, 26), widths=(8, 16, 16), num_keypoints=8).train(train)
    x = torch.rand(6, 3, 28, 34)
    if layout != "nchw":  # as RGB.normalize hands it over: the (B, H, W, C) pixels seen as (B, C, H, W)
        x = torch.rand(6, 28, 34, 3).movedim(-1, 1)
    if layout == "window":  # as the 'local' view slices it
        x = torch.rand(6, 40, 44, 3).movedim(-1, 1)[:, :, 6:34, 5:39]
    (a, ga), (b, gb) = _run_encoder(enc, x, True), _run_encoder(enc, x, False)
    assert torch.allclose(a, b, atol=1e-5)
    _close_grads(ga, gb)
    # the same RNG state gives the same crops in both paths, another state other crops
    if train:
        c, _ = _run_encoder(enc, x, False, seed=2)
        assert not torch.allclose(b, c)


def test_image_encoder_without_crop_and_uint8_match():
    torch.manual_seed(0)
    enc = ImageEncoder(3, out_dim=8, widths=(8, 16), num_keypoints=4)
    img = torch.randint(0, 256, (3, 3, 16, 20), dtype=torch.uint8)
    (a, ga), (b, gb) = _run_encoder(enc, img, True), _run_encoder(enc, img, False)
    assert torch.allclose(a, b, atol=1e-5)
    _close_grads(ga, gb)


@pytest.mark.parametrize("hw", [(12, 32), (3, 8)])
def test_tactile_encoder_fast_path_matches_the_plain_one(hw):
    torch.manual_seed(0)
    enc = TactileEncoder(out_dim=16, widths=(8, 16), num_keypoints=8)
    x = torch.rand(5, 1, *hw)
    (a, ga), (b, gb) = _run_encoder(enc, x, True), _run_encoder(enc, x, False)
    assert torch.allclose(a, b, atol=1e-5)
    _close_grads(ga, gb)


def _expert(shapes, modality, views="modality", seed=0):
    keys = [k for k in shapes if k != "robot_state"]
    cfg = ExpertConfig.with_size("tiny", modality=modality, obs_keys=keys, num_subpolicies=2, views=views)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return ModalityExpert(cfg, shapes, None, NoiseSchedule())


def _batch(expert, shapes, B=4, seed=0):
    rng = np.random.default_rng(seed)
    obs = {}
    for k, s in shapes.items():
        full = (B, expert.cfg.n_obs_steps, *s)
        obs[k] = torch.from_numpy(rng.integers(0, 256, full, dtype=np.uint8) if k.startswith("rgb")
                                  else rng.random(full, dtype=np.float32))
    act = torch.from_numpy(rng.uniform(-1, 1, (B, expert.cfg.horizon, expert.cfg.action_dim)).astype(np.float32))
    return obs, act


@pytest.mark.parametrize("modality,shapes,views", [("rgb", RGB_SHAPES, "modality"), ("rgb", RGB_SHAPES, "init"),
                                                   ("tactile", TACTILE_SHAPES, "modality")])
def test_expert_conditions_and_loss_match_the_plain_path(modality, shapes, views):
    expert = _expert(shapes, modality, views).train()
    obs, act = _batch(expert, shapes)

    def run(reference):
        torch.manual_seed(7)  # the crops' draws
        expert.zero_grad()
        if reference:
            with plain_path(expert):
                conds = expert.conditions(expert.normalize_obs(obs))
                total, per = expert.loss(obs, act, torch.Generator().manual_seed(3), draws=2)
        else:
            conds = expert.conditions(expert.normalize_obs(obs))
            total, per = expert.loss(obs, act, torch.Generator().manual_seed(3), draws=2)
        total.backward()
        return [c.detach() for c in conds], total.detach(), per, _grads(expert)

    ca, ta, pa, ga = run(True)
    cb, tb, pb, gb = run(False)
    assert len(cb) == 2 and all(c.shape == (4, sp.cond_dim) for c, sp in zip(cb, expert.subpolicies))
    for x, y in zip(ca, cb):
        assert torch.allclose(x, y, atol=1e-5)
    assert torch.allclose(ta, tb, rtol=1e-5) and torch.allclose(pa, pb, rtol=1e-5)
    _close_grads(ga, gb)
    assert not any(e.reference for e in expert.modules() if isinstance(e, (ImageEncoder, TactileEncoder)))


def test_expert_parameter_names_are_those_of_the_plain_modules():
    """What an expert file stores: the fast path added no parameter, buffer or name."""
    expert = _expert(RGB_SHAPES, "rgb")
    enc = expert.subpolicies[0].encoders["rgb_left"].encoder
    assert [n for n, _ in enc.named_parameters()] == [
        "trunk.stem.0.weight", "trunk.stem.1.weight", "trunk.stem.1.bias",
        "trunk.blocks.0.conv1.weight", "trunk.blocks.0.norm1.weight", "trunk.blocks.0.norm1.bias",
        "trunk.blocks.0.conv2.weight", "trunk.blocks.0.norm2.weight", "trunk.blocks.0.norm2.bias",
        "trunk.blocks.1.conv1.weight", "trunk.blocks.1.norm1.weight", "trunk.blocks.1.norm1.bias",
        "trunk.blocks.1.conv2.weight", "trunk.blocks.1.norm2.weight", "trunk.blocks.1.norm2.bias",
        "trunk.blocks.1.shortcut.0.weight", "trunk.blocks.1.shortcut.1.weight", "trunk.blocks.1.shortcut.1.bias",
        "keypoints.log_temperature", "keypoints.proj.weight", "keypoints.proj.bias", "head.weight", "head.bias"]
    assert all(p.is_contiguous() for p in expert.parameters())  # files and optimizer state see the plain layout


def test_image_training_is_deterministic_and_resumes_with_the_prefetch(two_camera_data, tmp_path, one_thread):
    from consensus_cli.training.train_expert import train_expert
    from consensus_cli.training.trainer import TrainConfig

    kw = dict(size="tiny", show_progress=False)
    cfg = lambda **k: TrainConfig(steps=8, batch_size=4, seed=3, val_every=4, **k)
    for name in ("x", "y"):
        train_expert(two_camera_data, "rgb", tmp_path / f"{name}.st", train_cfg=cfg(), **kw)
    assert (tmp_path / "x.st").read_bytes() == (tmp_path / "y.st").read_bytes()
    train_expert(two_camera_data, "rgb", tmp_path / "part.st", train_cfg=cfg(stop_after=4), **kw)
    train_expert(two_camera_data, "rgb", tmp_path / "part.st", train_cfg=cfg(), resume=True, **kw)
    a, b = load_expert(tmp_path / "x.st").expert, load_expert(tmp_path / "part.st").expert
    for v1, v2 in zip(a.state_dict().values(), b.state_dict().values()):
        assert torch.allclose(v1, v2, atol=1e-6)
