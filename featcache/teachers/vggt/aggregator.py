"""VGGT's aggregator: a DINOv2 patch embedding, then alternating frame- and global-attention blocks."""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch import nn

from featcache.teachers.common.dinov2 import IMAGENET_MEAN, IMAGENET_STD, Block, DinoV2ViT, imagenet_normalize
from featcache.teachers.common.rope import (
    RotaryPositionEmbedding2D,
    alternating_pairs,
    check_images,
    pair_output,
    rope_tables,
)
from featcache.teachers.common.tokens import first_frame_apart
from featcache.teachers.vggt.config import VGGTConfig

__all__ = ["Aggregator", "IMAGENET_MEAN", "IMAGENET_STD"]


class Aggregator(nn.Module):
    """Maps ``[B, S, 3, H, W]`` RGB in [0, 1] to one ``[B, S, 5 + h*w, 2C]`` output per layer.

    Each output is the frame-attention block's tokens beside the global-attention block's tokens of that layer.
    ``forward`` returns all of them, as upstream does; ``layer_output`` runs only as far as one layer and keeps only
    that layer's output, which is all a teacher target needs.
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
        outputs = [torch.cat(pair, dim=-1) for pair in self._layers(images)]
        return outputs, self.patch_start_idx

    def layer_output(self, images: torch.Tensor, layer: int) -> torch.Tensor:
        """``forward(images)[0][layer]``, computed without the layers after it and without keeping the ones before.

        ``layer`` counts from 0, or from the end when negative (-1 = last).
        """
        return pair_output(self._layers(images), layer, self.config.depth)

    def _layers(self, images: torch.Tensor) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        """Each layer's (frame-attention, global-attention) tokens ``[B, S, 5 + h*w, C]``, computed as consumed."""
        check_images(images, self.config.patch_size)
        batch, frames, _, height, width = images.shape
        patch = self.config.patch_size
        # Normalised in the input's precision, then given to the network in its weights' (bf16 weights take bf16).
        # Neither the normalised images nor the patch embedding's output (of which the patch tokens are a view) is
        # bound to a name: each is freed once used, rather than held through all the blocks.
        tokens = torch.cat(
            (
                first_frame_apart(self.camera_token, batch, frames),
                first_frame_apart(self.register_token, batch, frames),
                self.patch_embed(
                    imagenet_normalize(images).reshape(batch * frames, 3, height, width).to(self.camera_token.dtype)
                ),
            ),
            dim=1,
        )
        frame_rope = global_rope = None
        if self.rope is not None:
            grid = (height // patch, width // patch)
            head_dim = tokens.shape[-1] // self.config.num_heads
            frame_rope, global_rope = rope_tables(self.rope, tokens, grid, self.patch_start_idx, head_dim, frames)
        pairs = alternating_pairs(tokens, zip(self.frame_blocks, self.global_blocks, strict=True), batch, frames,
                                  frame_rope, global_rope)  # fmt: skip
        del tokens  # each block's output replaces its input: the embedding's is not held through all the blocks
        yield from pairs
