"""Special tokens of the multi-frame trunks (VGGT's and VGGT-Ω's camera and register tokens)."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["first_frame_apart"]


def first_frame_apart(tokens: nn.Parameter, batch: int, frames: int) -> torch.Tensor:
    """Special tokens ``[1, 2, k, C]``: entry 0 for each sequence's first frame, entry 1 for the rest."""
    first = tokens[:, :1].expand(batch, 1, *tokens.shape[2:])
    rest = tokens[:, 1:].expand(batch, frames - 1, *tokens.shape[2:])
    return torch.cat((first, rest), dim=1).reshape(batch * frames, *tokens.shape[2:])
