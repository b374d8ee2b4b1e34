"""VGGT-Ω's pieces that are not VGGT's: DINOv3's RoPE and its key-masked qkv bias. The block itself is DINOv2's
(``featcache.teachers.dinov2.Block``: pre-norm, layer scale, exact GELU, the same query/key norms as VGGT's).

Where VGGT's RoPE (``featcache.teachers.vggt.layers``) differs from DINOv3's, as VGGT-Ω uses it:
- positions: VGGT's are integer (row + 1, column + 1); DINOv3's are the patch centres scaled into [-1, 1], both
  axes divided by the larger side (``normalize_coords="max"``), so a non-square grid does not fill [-1, 1] on its
  shorter axis;
- frequencies: VGGT's ``1 / 100^(2k/(d/2))`` per axis half; DINOv3's angle is ``2π·coordinate / periods[k]``, with
  ``periods`` a stored buffer (``…rope_embed.periods``, in the checkpoint);
- channel layout: VGGT rotates the two quarters inside each axis's half; DINOv3 lays out ``[θ_y, θ_x, θ_y, θ_x]``
  and rotates channel i with channel i + d/2 (``rotate_half`` over the whole head);
- the tokens in front of the patches (cls and storage tokens, or camera and register tokens) are not rotated at
  all, where VGGT gives them position (0, 0). Here they get a table row of cos 1, sin 0: the same numbers.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from featcache.teachers.common.dinov2 import Block
from featcache.teachers.common.rope import RopeTables

__all__ = ["HalfRotation", "MaskedBiasLinear", "RopeEmbedding", "omega_block"]


class RopeEmbedding(nn.Module):
    """DINOv3's ``RopePositionEmbedding`` (``normalize_coords="max"``, no augmentation at inference): the ``periods``
    buffer, and the tables of one frame's tokens made from it once per forward pass for every block."""

    def __init__(self, head_dim: int, base: float) -> None:
        super().__init__()
        quarter = head_dim // 4
        self.register_buffer("periods", base ** (2 * torch.arange(quarter, dtype=torch.float32) / (head_dim // 2)))

    def tables(self, rows: int, cols: int, prefix: int) -> RopeTables:
        """``[prefix + rows*cols, head_dim]`` float32 tables: ``prefix`` unrotated rows, then the patches row-major.

        The arithmetic is upstream's, operation for operation, in float32 whatever the weights' dtype."""
        periods = self.periods.float()
        longer = max(rows, cols)
        coords_y = torch.arange(0.5, rows, device=periods.device, dtype=torch.float32) / longer
        coords_x = torch.arange(0.5, cols, device=periods.device, dtype=torch.float32) / longer
        coords = torch.stack(torch.meshgrid(coords_y, coords_x, indexing="ij"), dim=-1).flatten(0, 1)
        coords = 2.0 * coords - 1.0
        angles = (2 * math.pi * coords[:, :, None] / periods[None, None, :]).flatten(1, 2).tile(2)
        half = angles.shape[-1] // 2
        sin = angles.sin()
        # The sign of rotate_half folded into the sines: rot([a, b]) * sin = [b, a] * [-sin, sin].
        sin = torch.cat((-sin[:, :half], sin[:, half:]), dim=-1)
        cos = angles.cos()
        ones = torch.ones(prefix, angles.shape[-1], device=angles.device)
        return RopeTables(torch.cat((ones, cos)), torch.cat((ones * 0, sin)))


class HalfRotation(nn.Module):
    """Applies the tables to q or k ``[..., T, head_dim]``: ``u·cos + rotate_half(u)·sin``, in float32 (upstream
    casts q and k up for it and back after), channel i rotating with channel i + head_dim/2. No state: one
    instance serves every block (``featcache.teachers.dinov2.Attention`` calls it as its ``rope``)."""

    def forward(self, u: torch.Tensor, tables: RopeTables) -> torch.Tensor:
        x = u.float()
        a, b = x.chunk(2, dim=-1)
        # (-b)*sin is computed as b*(-sin), the same number; the sum's order does not change it either.
        return torch.cat((b, a), dim=-1).mul_(tables.sin).add_(x * tables.cos).to(u.dtype)


class MaskedBiasLinear(nn.Linear):
    """DINOv3's ``LinearKMaskedBias``: the bias multiplied by the stored ``bias_mask`` buffer (1 on the query and
    value thirds, 0 on the key third in the released weights), so a trained key bias never reaches the keys.

    Upstream's aggregator never sets the mask: it comes from the checkpoint, and so it does here (strictly: a
    checkpoint without it is refused). It starts as the released mask so that a random-weight model (tests,
    benchmarks) computes as a loaded one."""

    def __init__(self, in_features: int, out_features: int) -> None:
        super().__init__(in_features, out_features)
        third = out_features // 3
        mask = torch.ones(out_features)
        mask[third : 2 * third] = 0
        self.register_buffer("bias_mask", mask)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.weight, self.bias * self.bias_mask.to(self.bias.dtype))


def omega_block(dim: int, num_heads: int, mlp_ratio: float, norm_eps: float, qk_norm: bool,
                rotation: HalfRotation | None) -> Block:  # fmt: skip
    """One VGGT-Ω block (patch-embed, frame and inter-frame blocks share the structure): DINOv2's block with its
    fused qkv projection's bias key-masked. Layer scale starts at 1 (only a random-weight model sees it)."""
    block = Block(dim, num_heads, mlp_ratio, norm_eps=norm_eps, qk_norm=qk_norm, rope=rotation, init_value=1.0)
    block.attn.qkv = MaskedBiasLinear(dim, 3 * dim)
    return block
