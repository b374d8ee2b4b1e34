"""Pi3's trunk (yyfz/Pi3 ``Pi3.encoder`` and ``Pi3.decode``): what a geometry target needs, the heads left out.

The encoder is DINOv2's ViT with registers (``featcache.teachers.dinov2``); the decoder's ``BlockRope`` blocks are
the same pre-norm block with query/key norms and VGGT's 2D RoPE (``featcache.teachers.vggt.layers``: the same
CroCo rotation, frequency 100, register tokens at position 0 and patches at (row + 1, col + 1)). Unlike VGGT there
is no camera token and no reference frame: every frame gets the same register tokens.
"""

from __future__ import annotations

from collections.abc import Iterator
from itertools import islice

import torch
from torch import nn

from featcache.errors import TeacherError
from featcache.teachers.dinov2 import Block, DinoV2ViT, imagenet_normalize
from featcache.teachers.pi3.config import Pi3Config
from featcache.teachers.vggt.layers import RopeTables, RotaryPositionEmbedding2D, token_positions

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
        depth = self.config.depth
        if not -depth <= layer < depth:
            raise TeacherError(f"layer {layer} out of range for a Pi3 of {depth} decoder block pairs")
        frame_out, global_out = next(islice(self._pairs(images), layer % depth, None))
        return torch.cat((frame_out, global_out), dim=-1)

    def _pairs(self, images: torch.Tensor) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        if images.ndim != 5 or images.shape[2] != 3:
            raise TeacherError(f"expected images [B, N, 3, H, W], got {list(images.shape)}")
        batch, frames, _, height, width = images.shape
        patch = self.config.patch_size
        if height % patch or width % patch:
            raise TeacherError(f"image height and width must be multiples of {patch}, got {height}x{width}")
        hidden = self.encode(images)
        registers = self.register_token.expand(batch, frames, -1, -1).reshape(batch * frames, -1, hidden.shape[-1])
        tokens = torch.cat((registers, hidden), dim=1)
        n_tokens, dim = tokens.shape[1:]
        positions = token_positions(height // patch, width // patch, self.patch_start_idx, tokens.device)
        frame_rope = self.rope.tables(positions, dim // self.config.decoder.num_heads).to(tokens.dtype)
        global_rope = RopeTables(*(table.repeat(frames, 1) for table in frame_rope))
        blocks = iter(self.decoder)
        for frame_block, global_block in zip(blocks, blocks, strict=True):
            tokens = frame_block(tokens.reshape(batch * frames, n_tokens, dim), pos=frame_rope)
            frame_out = tokens.reshape(batch, frames, n_tokens, dim)
            tokens = global_block(tokens.reshape(batch, frames * n_tokens, dim), pos=global_rope)
            yield frame_out, tokens.reshape(batch, frames, n_tokens, dim)
            del frame_out
