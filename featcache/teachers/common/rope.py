"""The 2D rotary position embedding of VGGT's and Pi3's blocks (CroCo's rotation), and the frame-wise and global
attention blocks they alternate (``alternating_pairs``); the blocks themselves are DINOv2's
(``featcache.teachers.common.dinov2``)."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from itertools import islice
from typing import NamedTuple

import torch
from torch import nn

from featcache.errors import TeacherError
from featcache.teachers.common.settings import check_layer

__all__ = [
    "RopeTables",
    "RotaryPositionEmbedding2D",
    "alternating_pairs",
    "check_images",
    "pair_output",
    "rope_tables",
    "token_positions",
]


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


def check_images(images: torch.Tensor, patch: int) -> None:
    """Refuse what is not ``[B, S, 3, H, W]`` with H and W multiples of ``patch``."""
    if images.ndim != 5 or images.shape[2] != 3:
        raise TeacherError(f"expected images [B, S, 3, H, W], got {list(images.shape)}")
    height, width = images.shape[-2:]
    if height % patch or width % patch:
        raise TeacherError(f"image height and width must be multiples of {patch}, got {height}x{width}")


def rope_tables(rope: RotaryPositionEmbedding2D, tokens: torch.Tensor, grid: tuple[int, int], special: int,
                head_dim: int, frames: int) -> tuple[RopeTables, RopeTables]:  # fmt: skip
    """(frame-wise, global) tables for ``tokens`` ``[B*S, special + rows*cols, C]`` in their dtype: a global block sees
    the S frames of a sequence one after another, each with the same positions."""
    positions = token_positions(*grid, special, tokens.device)
    frame_rope = rope.tables(positions, head_dim).to(tokens.dtype)
    return frame_rope, RopeTables(*(table.repeat(frames, 1) for table in frame_rope))


def alternating_pairs(
    tokens: torch.Tensor,
    blocks: Iterable[tuple[nn.Module, nn.Module]],
    batch: int,
    frames: int,
    frame_rope: RopeTables | None,
    global_rope: RopeTables | None,
) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """Each (frame-wise, global) block pair's outputs ``[B, S, T, C]`` for ``tokens`` ``[B*S, T, C]``, computed as
    consumed: a frame-wise block attends within each frame, the global block after it across the S frames."""
    n_tokens, dim = tokens.shape[1:]
    for frame_block, global_block in blocks:
        tokens = frame_block(tokens.reshape(batch * frames, n_tokens, dim), pos=frame_rope)
        frame_out = tokens.reshape(batch, frames, n_tokens, dim)
        tokens = global_block(tokens.reshape(batch, frames * n_tokens, dim), pos=global_rope)
        yield frame_out, tokens.reshape(batch, frames, n_tokens, dim)
        # Whoever wanted this layer has it now: not kept alive through the next layer's frame block.
        del frame_out


def pair_output(pairs: Iterator[tuple[torch.Tensor, torch.Tensor]], layer: int, depth: int) -> torch.Tensor:
    """The ``layer``-th of ``depth`` pairs (from the end when negative), its two outputs side by side, without
    computing the pairs after it."""
    check_layer(layer, depth)
    frame_out, global_out = next(islice(pairs, layer % depth, None))
    return torch.cat((frame_out, global_out), dim=-1)
