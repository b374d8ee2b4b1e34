"""VGGT's 2D rotary position embedding; its transformer blocks are DINOv2's (``featcache.teachers.dinov2``)."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

__all__ = ["RopeTables", "RotaryPositionEmbedding2D", "token_positions"]


class RopeTables(NamedTuple):
    """``[T, head_dim]`` tables of every token's angles, both axes side by side as the channels are: their cosines,
    and their sines with the rotation's sign folded in (negated on the first quarter of each axis's half)."""

    cos: torch.Tensor
    sin: torch.Tensor

    def to(self, dtype: torch.dtype) -> RopeTables:
        return RopeTables(self.cos.to(dtype), self.sin.to(dtype))


class RotaryPositionEmbedding2D(nn.Module):
    """2D RoPE: the first half of each head's channels rotates with the row, the second half with the column.

    The tables are made once per forward pass (``tables``) and shared by every block: the positions are the same in
    all of them, and making them inside each block, as upstream does, reads the largest position back to the host
    (a device sync) four times per block. The angles and their sines and cosines are computed in float32: upstream
    rounds the angles to the tokens' dtype first, which in bf16 puts an angle of 37 rad up to 0.125 rad off. The
    rotation runs in the dtype of the tokens it is given (the aggregator casts the tables to it: ``RopeTables.to``).
    For float32 tokens every element is upstream's arithmetic, ``x*cos + rotate_half(x)*sin``, where ``(-b)*sin`` is
    computed as ``b*(-sin)``, the same number.
    """

    def __init__(self, frequency: float) -> None:
        super().__init__()
        self.frequency = frequency

    def tables(self, positions: torch.Tensor, head_dim: int) -> RopeTables:
        """``positions``: ``[T, 2]`` (row, column) of each token; float32 tables."""
        dim = head_dim // 2
        inv_freq = 1.0 / (self.frequency ** (torch.arange(0, dim, 2, device=positions.device).float() / dim))
        cos, sin = [], []
        for axis in (0, 1):
            angles = torch.outer(positions[:, axis].float(), inv_freq)
            cos.append(torch.cat((angles, angles), dim=-1).cos())
            sin.append(torch.cat((-angles.sin(), angles.sin()), dim=-1))
        return RopeTables(torch.cat(cos, dim=-1), torch.cat(sin, dim=-1))

    def forward(self, x: torch.Tensor, tables: RopeTables) -> torch.Tensor:
        """``x``: ``[..., T, head_dim]``; within each axis's half, the two quarters rotate into each other."""
        a, b, c, d = x.split(x.shape[-1] // 4, dim=-1)
        # In place, so two temporaries the size of x are live rather than four (attention's memory peaks here);
        # ``rotated*sin + x*cos`` is the same sum as upstream's ``x*cos + rotated*sin``.
        return torch.cat((b, a, d, c), dim=-1).mul_(tables.sin).add_(x * tables.cos)


def token_positions(rows: int, cols: int, special: int, device: torch.device) -> torch.Tensor:
    """``[special + rows*cols, 2]`` RoPE positions of one frame's tokens: the special tokens share (0, 0), the patch
    at (r, c), row-major, sits at (r+1, c+1)."""
    grid = torch.cartesian_prod(torch.arange(rows, device=device), torch.arange(cols, device=device)) + 1
    return torch.cat((torch.zeros(special, 2, dtype=grid.dtype, device=device), grid))
