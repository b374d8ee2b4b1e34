"""Pi3's trunk (yyfz/Pi3 ``Pi3.encoder`` and ``Pi3.decode``): what a geometry target needs, the heads left out.

The encoder is DINOv2's ViT with registers (``featcache.teachers.common.dinov2``); the decoder's ``BlockRope``
blocks are the same pre-norm block with query/key norms and VGGT's 2D RoPE (``featcache.teachers.common.rope``: the
same CroCo rotation, frequency 100, register tokens at position 0 and patches at (row + 1, col + 1)). Unlike VGGT
there is no camera token and no reference frame: every frame gets the same register tokens.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch import nn

from featcache.teachers.common.dinov2 import Block, DinoV2ViT, imagenet_normalize
from featcache.teachers.common.rope import (
    RotaryPositionEmbedding2D,
    alternating_pairs,
    check_images,
    pair_output,
    rope_tables,
)
from featcache.teachers.pi3.config import Pi3Config

__all__ = ["Pi3Trunk"]


class Pi3Trunk(nn.Module):
    """``[B, N, 3, H, W]`` RGB in [0, 1] → ``[B, N, 5 + h*w, 2C]``: the last decoder pair's frame-wise tokens beside
    its global tokens, what ``Pi3.decode`` returns (``layer_output``: another pair's)."""

    def __init__(self, config: Pi3Config) -> None:
        super().__init__()
        self.config = config
        enc, dec = config.encoder, config.decoder
        self.encoder = DinoV2ViT(enc.embed_dim, enc.depth, enc.num_heads, enc.mlp_ratio, img_size=enc.img_size,
                                 patch_size=enc.patch_size, num_register_tokens=enc.num_register_tokens,
                                 layer_scale_init=1e-5)  # fmt: skip
        self.rope = RotaryPositionEmbedding2D(dec.rope_freq)
        self.decoder = nn.ModuleList(
            Block(dec.embed_dim, dec.num_heads, dec.mlp_ratio, norm_eps=1e-6, qk_norm=dec.qk_norm, rope=self.rope,
                  init_value=dec.layer_scale_init)
            for _ in range(dec.depth)
        )  # fmt: skip
        self.register_token = nn.Parameter(torch.randn(1, 1, dec.num_register_tokens, dec.embed_dim) * 1e-6)
        self.patch_start_idx = config.patch_start_idx

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """The encoder's normed patch tokens ``[B*N, h*w, C]`` (upstream's ``x_norm_patchtokens``)."""
        batch, frames, _, height, width = images.shape
        pixels = imagenet_normalize(images).reshape(batch * frames, 3, height, width)
        return self.encoder(pixels.to(self.register_token.dtype))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.layer_output(images, -1)

    def layer_output(self, images: torch.Tensor, layer: int) -> torch.Tensor:
        """The ``layer``-th decoder pair's output (counted from 0, or from the end when negative; -1 is ``forward``'s),
        without the pairs after it."""
        return pair_output(self._pairs(images), layer, self.config.depth)

    def _pairs(self, images: torch.Tensor) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        check_images(images, self.config.patch_size)
        batch, frames, _, height, width = images.shape
        patch = self.config.patch_size
        hidden = self.encode(images)
        registers = self.register_token.expand(batch, frames, -1, -1).reshape(batch * frames, -1, hidden.shape[-1])
        tokens = torch.cat((registers, hidden), dim=1)
        del hidden
        head_dim = tokens.shape[-1] // self.config.decoder.num_heads
        frame_rope, global_rope = rope_tables(self.rope, tokens, (height // patch, width // patch),
                                              self.patch_start_idx, head_dim, frames)  # fmt: skip
        blocks = iter(self.decoder)  # frame-wise (even) and global (odd) in turn
        pairs = alternating_pairs(tokens, zip(blocks, blocks, strict=True), batch, frames, frame_rope, global_rope)
        del tokens  # each block's output replaces its input
        yield from pairs
