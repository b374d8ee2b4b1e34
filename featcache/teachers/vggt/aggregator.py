"""VGGT's aggregator: a DINOv2 patch embedding, then alternating frame- and global-attention blocks."""

from __future__ import annotations

import torch
from torch import nn

from featcache.errors import TeacherError
from featcache.teachers.dinov2 import IMAGENET_MEAN, IMAGENET_STD, Block, DinoV2ViT, imagenet_normalize
from featcache.teachers.vggt.config import VGGTConfig
from featcache.teachers.vggt.layers import RotaryPositionEmbedding2D, grid_positions

__all__ = ["Aggregator", "IMAGENET_MEAN", "IMAGENET_STD"]


def _first_frame_apart(tokens: nn.Parameter, batch: int, frames: int) -> torch.Tensor:
    """Special tokens ``[1, 2, k, C]``: entry 0 for each sequence's first frame, entry 1 for the rest."""
    first = tokens[:, :1].expand(batch, 1, *tokens.shape[2:])
    rest = tokens[:, 1:].expand(batch, frames - 1, *tokens.shape[2:])
    return torch.cat((first, rest), dim=1).reshape(batch * frames, *tokens.shape[2:])


class Aggregator(nn.Module):
    """Maps ``[B, S, 3, H, W]`` RGB in [0, 1] to one ``[B, S, 5 + h*w, 2C]`` output per layer.

    Each output is the frame-attention block's tokens beside the global-attention block's tokens of that layer.
    """

    def __init__(self, config: VGGTConfig) -> None:
        super().__init__()
        self.config = config
        dim = config.embed_dim
        vit = config.patch_embed
        self.patch_embed = DinoV2ViT(
            vit.embed_dim,
            vit.depth,
            vit.num_heads,
            vit.mlp_ratio,
            img_size=config.img_size,
            patch_size=config.patch_size,
            num_register_tokens=config.num_register_tokens,
            layer_scale_init=1.0,
        )
        self.rope = RotaryPositionEmbedding2D(config.rope_freq) if config.rope_freq > 0 else None

        def blocks() -> nn.ModuleList:
            return nn.ModuleList(
                Block(dim, config.num_heads, config.mlp_ratio, norm_eps=1e-5, qk_norm=config.qk_norm, rope=self.rope)
                for _ in range(config.depth)
            )

        self.frame_blocks = blocks()
        self.global_blocks = blocks()
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, dim))
        self.register_token = nn.Parameter(torch.randn(1, 2, config.num_register_tokens, dim))
        self.patch_start_idx = config.patch_start_idx

    def forward(self, images: torch.Tensor) -> tuple[list[torch.Tensor], int]:
        if images.ndim != 5 or images.shape[2] != 3:
            raise TeacherError(f"expected images [B, S, 3, H, W], got {list(images.shape)}")
        batch, frames, _, height, width = images.shape
        patch = self.config.patch_size
        if height % patch or width % patch:
            raise TeacherError(f"image height and width must be multiples of {patch}, got {height}x{width}")
        images = imagenet_normalize(images).reshape(batch * frames, 3, height, width)

        patches = self.patch_embed(images)
        tokens = torch.cat(
            (
                _first_frame_apart(self.camera_token, batch, frames),
                _first_frame_apart(self.register_token, batch, frames),
                patches,
            ),
            dim=1,
        )
        n_tokens, dim = tokens.shape[1], tokens.shape[2]
        pos = None
        if self.rope is not None:
            # Patches sit at (row+1, col+1); the special tokens share position (0, 0).
            pos = grid_positions(batch * frames, height // patch, width // patch, images.device) + 1
            special = torch.zeros(batch * frames, self.patch_start_idx, 2, device=images.device, dtype=pos.dtype)
            pos = torch.cat((special, pos), dim=1)

        outputs = []
        for frame_block, global_block in zip(self.frame_blocks, self.global_blocks, strict=True):
            tokens = frame_block(tokens.reshape(batch * frames, n_tokens, dim), pos=pos)
            frame_out = tokens.reshape(batch, frames, n_tokens, dim)
            global_pos = None if pos is None else pos.reshape(batch, frames * n_tokens, 2)
            tokens = global_block(tokens.reshape(batch, frames * n_tokens, dim), pos=global_pos)
            global_out = tokens.reshape(batch, frames, n_tokens, dim)
            outputs.append(torch.cat((frame_out, global_out), dim=-1))
        return outputs, self.patch_start_idx
