"""Shapes and behaviour of the network building blocks (fast, CPU)."""

import pytest
import torch

from consensus_cli.networks import (
    ConditionalUnet1D,
    ConvTrunk,
    ImageEncoder,
    MLPEncoder,
    PointSetEncoder,
    SinusoidalStepEmbedding,
    SpatialSoftmax,
    TactileEncoder,
    count_parameters,
)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def test_step_embedding_shape_and_distinct():
    emb = SinusoidalStepEmbedding(64)
    out = emb(torch.arange(5))
    assert out.shape == (5, 64)
    assert not torch.allclose(out[1], out[2])
    assert emb(torch.tensor([3.5])).shape == (1, 64)
    assert SinusoidalStepEmbedding(7)(torch.arange(2)).shape == (2, 7)


@pytest.mark.parametrize("down_dims", [(32, 64, 128), (64, 128, 256)])
def test_unet_shapes(down_dims):
    net = ConditionalUnet1D(action_dim=7, cond_dim=20, down_dims=down_dims)
    out = net(torch.randn(3, 16, 7), torch.randint(0, 100, (3,)), torch.randn(3, 20))
    assert out.shape == (3, 16, 7)


def test_unet_small_dims_and_other_horizons():
    net = ConditionalUnet1D(2, 4, down_dims=(16, 32), n_groups=8, step_embed_dim=16)
    for T in (2, 8, 10):
        assert net(torch.randn(2, T, 2), torch.tensor([0, 5]), torch.randn(2, 4)).shape == (2, T, 2)
    net = ConditionalUnet1D(2, 4, down_dims=(12, 20), n_groups=8)  # gcd fallback for groups
    assert net(torch.randn(1, 4, 2), torch.tensor([1]), torch.randn(1, 4)).shape == (1, 4, 2)


def test_unet_depends_on_cond_and_step():
    net = ConditionalUnet1D(4, 8, down_dims=(32, 64, 128)).eval()
    x, k, c = torch.randn(2, 16, 4), torch.tensor([10, 10]), torch.randn(2, 8)
    with torch.no_grad():
        base = net(x, k, c)
        assert (net(x, k, c + 1.0) - base).abs().max() > 1e-4
        assert (net(x, torch.tensor([50, 50]), c) - base).abs().max() > 1e-4
        assert torch.allclose(net(x, k, c), base)


def test_unet_bad_horizon_raises():
    net = ConditionalUnet1D(4, 8, down_dims=(32, 64, 128))
    with pytest.raises(ValueError, match="divisible"):
        net(torch.randn(2, 14, 4), torch.tensor([1, 2]), torch.randn(2, 8))
    with pytest.raises(ValueError):
        net(torch.randn(2, 16, 5), torch.tensor([1, 2]), torch.randn(2, 8))


def test_unet_overfits_one_batch():
    net = ConditionalUnet1D(2, 4, down_dims=(16, 32), step_embed_dim=16)
    x, k, c = torch.randn(8, 8, 2), torch.randint(0, 100, (8,)), torch.randn(8, 4)
    target = torch.randn(8, 8, 2)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(200):  # stops as soon as the loss has dropped 10x (typically ~20 steps)
        loss = torch.nn.functional.mse_loss(net(x, k, c), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if losses[-1] < losses[0] / 10:
            break
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])


def test_count_parameters():
    lin = torch.nn.Linear(3, 4)
    assert count_parameters(lin) == 16
    lin.bias.requires_grad_(False)
    assert count_parameters(lin, trainable_only=True) == 12


def test_conv_trunk_shape_and_no_batchnorm():
    trunk = ConvTrunk(3, widths=(8, 16, 32))
    assert trunk.out_channels == 32
    assert trunk(torch.randn(2, 3, 32, 40)).shape == (2, 32, 8, 10)
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in trunk.modules())


def test_spatial_softmax_one_hot():
    H, W, K = 5, 7, 4
    ss = SpatialSoftmax(K, num_keypoints=K)
    with torch.no_grad():
        ss.proj.weight.copy_(torch.eye(K).reshape(K, K, 1, 1))
        ss.proj.bias.zero_()
    feat = torch.zeros(1, K, H, W)
    pix = [(0, 0), (4, 6), (2, 3), (1, 5)]  # (row, col) per keypoint
    for i, (r, c) in enumerate(pix):
        feat[0, i, r, c] = 100.0
    out = ss(feat).reshape(K, 2)
    expect = torch.tensor([[-1 + 2 * c / (W - 1), -1 + 2 * r / (H - 1)] for r, c in pix])
    assert torch.allclose(out, expect, atol=1e-4)
    assert SpatialSoftmax(16, 32)(torch.randn(3, 16, 6, 6)).shape == (3, 64)
    assert SpatialSoftmax(16, 8, temperature_learnable=False).log_temperature.requires_grad is False


def test_image_encoder_crop_modes():
    enc = ImageEncoder(3, out_dim=16, crop_shape=(20, 24), widths=(8, 16), num_keypoints=8)
    img = torch.rand(4, 3, 28, 32)
    enc.eval()
    with torch.no_grad():
        a, b = enc(img), enc(img)
        assert a.shape == (4, 16)
        assert torch.equal(a, b)
        # centre crop: changing pixels outside the central window does not change the output
        img2 = img.clone()
        img2[:, :, :4] = 0.0
        img2[:, :, :, :4] = 0.0
        assert torch.allclose(enc(img2), a)
        enc.train()
        c, d = enc(img), enc(img)
        assert c.shape == (4, 16)
        assert not torch.allclose(c, d)
    # each sample gets its own crop offset
    torch.manual_seed(1)
    crops = enc.crop(img[:1].expand(64, -1, -1, -1))
    assert len({tuple(cr.flatten()[:5].tolist()) for cr in crops}) > 1
    # and each random crop is the input's window at that offset, every channel and pixel in place
    grid = torch.arange(2 * 3 * 28 * 32, dtype=torch.float32).view(2, 3, 28, 32)
    for i, cr in enumerate(enc.crop(grid)):
        top, left = divmod(int(cr[0, 0, 0]) - i * 3 * 28 * 32, 32)
        assert cr.shape == (3, 20, 24)
        assert torch.equal(cr, grid[i, :, top:top + 20, left:left + 24])


def test_image_encoder_no_crop_and_bad_crop():
    enc = ImageEncoder(3, out_dim=8, widths=(8, 16), num_keypoints=4)
    assert enc(torch.rand(2, 3, 16, 16)).shape == (2, 8)
    with pytest.raises(ValueError):
        ImageEncoder(3, crop_shape=(40, 40), widths=(8,))(torch.rand(1, 3, 16, 16))


@pytest.mark.parametrize("hw", [(12, 32), (6, 16), (3, 8)])
def test_tactile_encoder_shapes(hw):
    enc = TactileEncoder(out_dim=32)
    assert enc(torch.rand(3, 1, *hw)).shape == (3, 32)


def test_tactile_encoder_sensitive_to_location_and_magnitude():
    enc = TactileEncoder(out_dim=32).eval()
    pads = torch.zeros(3, 1, 12, 32)
    pads[0, 0, 2:5, 2:6] = 1.0   # top-left contact
    pads[1, 0, 7:10, 25:29] = 1.0  # bottom-right contact, same total pressure
    pads[2, 0, 2:5, 2:6] = 3.0   # same place, three times the pressure
    with torch.no_grad():
        out = enc(pads)
    scale = out.abs().mean()
    assert (out[0] - out[1]).abs().mean() > 0.01 * scale
    assert (out[0] - out[2]).abs().mean() > 0.01 * scale


def test_point_set_encoder_permutation_and_mask():
    enc = PointSetEncoder(3, hidden=(16, 32), out_dim=8)
    pts = torch.randn(2, 50, 3)
    out = enc(pts)
    assert out.shape == (2, 8)
    perm = torch.randperm(50)
    assert torch.allclose(enc(pts[:, perm]), out, atol=1e-6)
    mask = torch.zeros(2, 50, dtype=torch.bool)
    mask[:, :30] = True
    ref = enc(pts[:, :30])
    garbage = pts.clone()
    garbage[:, 30:] = float("nan")
    masked = enc(garbage, mask)
    assert torch.allclose(masked, ref, atol=1e-6)
    # all-masked row -> zeros, and gradients stay finite
    mask[1] = False
    pts.requires_grad_(True)
    res = enc(pts, mask)
    assert torch.equal(res[1], torch.zeros(8))
    res.sum().backward()
    assert torch.isfinite(pts.grad).all()


def test_mlp_encoder():
    enc = MLPEncoder(9, hidden=(32, 32), out_dim=16)
    assert enc(torch.randn(5, 9)).shape == (5, 16)
    assert any(isinstance(m, torch.nn.LayerNorm) for m in enc.modules())
