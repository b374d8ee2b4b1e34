"""VGGT's 2D rotary position embedding; its transformer blocks are DINOv2's (``featcache.teachers.dinov2``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["RotaryPositionEmbedding2D", "grid_positions"]


class RotaryPositionEmbedding2D(nn.Module):
    """2D RoPE: the first half of each head's channels rotates with the row, the second half with the column."""

    def __init__(self, frequency: float) -> None:
        super().__init__()
        self.frequency = frequency

    def _rotate_1d(self, x: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        dim = x.shape[-1]
        inv_freq = 1.0 / (self.frequency ** (torch.arange(0, dim, 2, device=x.device).float() / dim))
        steps = torch.arange(int(positions.max()) + 1, device=x.device, dtype=inv_freq.dtype)
        angles = torch.outer(steps, inv_freq).to(x.dtype)
        angles = torch.cat((angles, angles), dim=-1)
        cos = F.embedding(positions, angles.cos())[:, None]
        sin = F.embedding(positions, angles.sin())[:, None]
        half = dim // 2
        rotated = torch.cat((-x[..., half:], x[..., :half]), dim=-1)
        return x * cos + rotated * sin

    def forward(self, x: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        rows, cols = x.chunk(2, dim=-1)
        return torch.cat(
            (self._rotate_1d(rows, positions[..., 0]), self._rotate_1d(cols, positions[..., 1])), dim=-1
        )


def grid_positions(batch: int, height: int, width: int, device: torch.device) -> torch.Tensor:
    """(row, column) of each patch, row-major, for ``batch`` images: ``[batch, height*width, 2]``."""
    grid = torch.cartesian_prod(torch.arange(height, device=device), torch.arange(width, device=device))
    return grid.unsqueeze(0).expand(batch, -1, -1)
