"""G same-shaped noise predictors run as one network: the fast path of composed sampling.

A composed policy evaluates every sub-policy of every expert at every denoising step,

    eps(a^k, s, k) = sum_m c_m(s) eps_m(a^k, k, e_m),   m over all (expert i, sub-policy j),

and at batch 1 each of those U-Nets is a few hundred tiny kernels whose cost is call overhead, not
arithmetic. `StackedUnet1D` takes G ConditionalUnet1D of one architecture (their conditioning widths may
differ) and evaluates all of them together:

- weights stacked along a leading member axis; activations channels-last, (G, B, T, C);
- every convolution an im2col batched matmul, (G, B*T, C_in*k) @ (G, C_in*k, C_out): one kernel for all G
  members, and no fall into the slow conv path that PyTorch's CPU conv1d takes at batch 1;
- the FiLM scale and bias of every block depend only on (k, e_m), so they are computed once per action
  chunk for every step k of the sampler, not once per step and member;
- GroupNorm of all members in one call (the member axis folded into the batch).

The weights are a snapshot taken at construction (inference only): rebuild it after training changes
them. `ConditionalUnet1D.forward` stays the reference path that tests compare against.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from consensus_cli.networks.unet import ConditionalResidualBlock1D, ConditionalUnet1D, Conv1dBlock

__all__ = ["StackedUnet1D", "architecture"]


def architecture(unet: ConditionalUnet1D) -> tuple:
    """What must agree for two U-Nets to be stacked (the conditioning width may differ)."""
    conv = unet.final_conv[0].block[0]
    gn = unet.final_conv[0].block[1]
    return (unet.action_dim, unet.down_dims, conv.kernel_size[0], gn.num_groups,
            unet.step_encoder[0].dim, len(unet.up_modules))


def _stack(tensors: Sequence[Tensor]) -> Tensor:
    return torch.stack([t.detach() for t in tensors])


class _Conv:
    """Stacked Conv1d (or ConvTranspose1d as a conv over the zero-interleaved input) as im2col + bmm."""

    def __init__(self, convs: Sequence[nn.Module]):
        c0 = convs[0]
        self.transposed = isinstance(c0, nn.ConvTranspose1d)
        self.k, self.stride, self.pad = c0.kernel_size[0], c0.stride[0], c0.padding[0]
        if self.transposed:
            # y[n] = sum_j u[n + j] W[:, :, k-1-j]^T over u = x with stride-1 zeros between samples, padded by
            # k-1-p on both sides: the transposed conv as an ordinary one with the kernel flipped
            w = [c.weight.detach().flip(-1).transpose(0, 1) for c in convs]  # (C_out, C_in, k)
            self.lpad = self.k - 1 - self.pad
        else:
            w = [c.weight.detach() for c in convs]  # (C_out, C_in, k)
            self.lpad = self.pad
        self.cout, self.cin = w[0].shape[:2]
        # (G, C_in * k, C_out), rows in unfold's (c, j) order; rows-first bmm is the fast orientation on CPU
        self.weight = torch.stack([wi.permute(1, 2, 0).reshape(self.cin * self.k, self.cout) for wi in w]).contiguous()
        self.bias = _stack([c.bias for c in convs]).unsqueeze(1)  # (G, 1, C_out)

    def __call__(self, x: Tensor) -> Tensor:
        """(G, B, T, C_in) -> (G, B, T_out, C_out), channels-last."""
        G, B, T, C = x.shape
        stride = self.stride
        if self.transposed:
            if stride > 1:
                up = x.new_zeros(G, B, (T - 1) * stride + 1, C)
                up[:, :, ::stride] = x
                x = up
            stride = 1
        if self.k == 1:
            cols, T_out = x.reshape(G, B * T, C), T
        else:
            x = F.pad(x, (0, 0, self.lpad, self.lpad))
            cols = x.unfold(2, self.k, stride)  # (G, B, T_out, C, k)
            T_out = cols.shape[2]
            cols = cols.reshape(G, B * T_out, C * self.k)
        return torch.baddbmm(self.bias, cols, self.weight).view(G, B, T_out, self.cout)


class _GroupNormMish:
    """Stacked GroupNorm (per member, sample and group) followed by Mish, channels-last."""

    def __init__(self, norms: Sequence[nn.GroupNorm]):
        self.groups, self.eps = norms[0].num_groups, norms[0].eps
        self.gamma = _stack([n.weight for n in norms])[:, None, None, :]  # (G, 1, 1, C)
        self.beta = _stack([n.bias for n in norms])[:, None, None, :]

    def __call__(self, x: Tensor) -> Tensor:
        G, B, T, C = x.shape
        # (G*B, C, T, 1) in channels_last memory format is this tensor as it lies: GroupNorm's channels-last
        # kernel normalizes it in place of a transposing copy
        xn = F.group_norm(x.reshape(G * B, T, 1, C).permute(0, 3, 1, 2), self.groups, eps=self.eps)
        return F.mish(torch.addcmul(self.beta, xn.permute(0, 2, 3, 1).reshape(G, B, T, C), self.gamma))


class _Block:
    """Stacked Conv1dBlock: conv -> GroupNorm -> Mish."""

    def __init__(self, blocks: Sequence[Conv1dBlock]):
        self.conv = _Conv([b.block[0] for b in blocks])
        self.norm = _GroupNormMish([b.block[1] for b in blocks])

    def __call__(self, x: Tensor) -> Tensor:
        return self.norm(self.conv(x))


class _ResBlock:
    """Stacked ConditionalResidualBlock1D; its FiLM (1 + scale, bias) comes precomputed per step."""

    def __init__(self, blocks: Sequence[ConditionalResidualBlock1D]):
        self.members = list(blocks)
        self.block1 = _Block([b.block1 for b in blocks])
        self.block2 = _Block([b.block2 for b in blocks])
        self.residual = None if isinstance(blocks[0].residual_conv, nn.Identity) else _Conv(
            [b.residual_conv for b in blocks])
        self.channels = blocks[0].out_channels

    def __call__(self, x: Tensor, film: tuple[Tensor, Tensor]) -> Tensor:
        h = torch.addcmul(film[1], self.block1(x), film[0])  # h = (1 + scale) * h + bias
        h = self.block2(h)
        return h + (x if self.residual is None else self.residual(x))


class StackedUnet1D:
    """G ConditionalUnet1D of one architecture evaluated together (inference only, weights snapshotted).

    Usage per action chunk: ``tables = stacked.film_tables(steps, conds)`` once, then per denoising step
    ``stacked(a_k, tables[k])`` -> (G, B, T, A), member m's noise prediction at [m].
    """

    def __init__(self, unets: Sequence[ConditionalUnet1D]):
        if not unets:
            raise ValueError("StackedUnet1D needs at least one U-Net")
        arch = architecture(unets[0])
        if any(architecture(u) != arch for u in unets[1:]):
            raise ValueError("StackedUnet1D stacks U-Nets of one architecture only; group them by architecture()")
        self.unets = list(unets)
        self.size = len(unets)
        self.action_dim = unets[0].action_dim
        self.horizon_multiple = unets[0].horizon_multiple
        zipped = lambda attr: list(zip(*[getattr(u, attr) for u in unets]))  # noqa: E731 (per-level members)
        self.down = [(_ResBlock([m[0] for m in lvl]), _ResBlock([m[1] for m in lvl]),
                      None if isinstance(lvl[0][2], nn.Identity) else _Conv([m[2] for m in lvl]))
                     for lvl in zipped("down_modules")]
        self.mid = [_ResBlock(list(ms)) for ms in zipped("mid_modules")]
        self.up = [(_ResBlock([m[0] for m in lvl]), _ResBlock([m[1] for m in lvl]), _Conv([m[2] for m in lvl]))
                   for lvl in zipped("up_modules")]
        self.final_block = _Block([u.final_conv[0] for u in unets])
        self.final_conv = _Conv([u.final_conv[1] for u in unets])
        # per member: every residual block's FiLM Linear, output rows side by side (block order of _res_blocks)
        self.film_weights = []
        for m in range(self.size):
            layers = [blk.members[m].cond_encoder for blk in self._res_blocks()]
            if not all(isinstance(enc[0], nn.Mish) and isinstance(enc[1], nn.Linear) for enc in layers):
                raise ValueError("StackedUnet1D expects FiLM encoders Mish -> Linear, as ConditionalUnet1D builds them")
            self.film_weights.append((torch.cat([enc[1].weight.detach() for enc in layers]),
                                      torch.cat([enc[1].bias.detach() for enc in layers])))

    def _res_blocks(self) -> list[_ResBlock]:
        return [b for lvl in self.down for b in lvl[:2]] + self.mid + [b for lvl in self.up for b in lvl[:2]]

    @torch.no_grad()
    def film_tables(self, steps: Sequence[int], conds: Sequence[Tensor]) -> dict[int, list[tuple[Tensor, Tensor]]]:
        """{k: [(1 + scale, bias) per residual block, each (G, B, 1, C)]} for every step k of ``steps``.

        g = [step_embedding(k), e_m] as in ConditionalUnet1D.forward, for all S steps and B samples at once.
        Every block's FiLM is Linear(Mish(g)) of the same g, so a member's blocks share one Mish and one
        matmul with their Linear weights side by side: the FiLM work of a whole chunk in 2 G calls."""
        if len(conds) != self.size:
            raise ValueError(f"{len(conds)} conditionings for {self.size} stacked U-Nets")
        steps = [int(k) for k in steps]
        S, B = len(steps), conds[0].shape[0]
        ks = torch.tensor(steps, device=conds[0].device)
        sb = []
        for u, c, (w, b) in zip(self.unets, conds, self.film_weights):
            step = u.step_encoder(ks).to(c.dtype)  # (S, step_dim)
            g = torch.cat([step[:, None].expand(S, B, -1), c[None].expand(S, B, -1)], -1).reshape(S * B, -1)
            sb.append(F.linear(F.mish(g), w, b))  # (S*B, sum of 2 C over blocks)
        sb = torch.stack(sb).view(self.size, S, B, 1, -1)
        per_block, at = [], 0
        for blk in self._res_blocks():
            C = blk.channels
            per_block.append((1 + sb[..., at:at + C], sb[..., at + C:at + 2 * C]))
            at += 2 * C
        return {k: [(sc[:, s], bi[:, s]) for sc, bi in per_block] for s, k in enumerate(steps)}

    @torch.no_grad()
    def __call__(self, a_k: Tensor, film: list[tuple[Tensor, Tensor]]) -> Tensor:
        """Every member's eps_m(a^k, k, e_m) for one step: a_k (B, T, A) -> (G, B, T, A)."""
        B, T, _ = a_k.shape
        if T % self.horizon_multiple:
            raise ValueError(f"horizon T={T} must be divisible by {self.horizon_multiple}")
        x = a_k.unsqueeze(0).expand(self.size, -1, -1, -1)  # (G, B, T, A): channels-last
        blocks = iter(film)
        skips = []
        for res1, res2, down in self.down:
            x = res2(res1(x, next(blocks)), next(blocks))
            skips.append(x)
            x = down(x) if down is not None else x
        for m in self.mid:
            x = m(x, next(blocks))
        for res1, res2, up in self.up:
            x = torch.cat([x, skips.pop()], dim=-1)
            x = res2(res1(x, next(blocks)), next(blocks))
            x = up(x)
        return self.final_conv(self.final_block(x))
