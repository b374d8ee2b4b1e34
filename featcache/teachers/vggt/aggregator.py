"""VGGT's aggregator: a DINOv2 patch embedding, then alternating frame- and global-attention blocks."""

from __future__ import annotations

from collections.abc import Iterator
from itertools import islice

import torch
from torch import nn

from featcache.errors import TeacherError
from featcache.teachers.dinov2 import IMAGENET_MEAN, IMAGENET_STD, Block, DinoV2ViT, imagenet_normalize
from featcache.teachers.vggt.config import VGGTConfig
from featcache.teachers.vggt.layers import RopeTables, RotaryPositionEmbedding2D, token_positions

__all__ = ["Aggregator", "IMAGENET_MEAN", "IMAGENET_STD"]


def _first_frame_apart(tokens: nn.Parameter, batch: int, frames: int) -> torch.Tensor:
    """Special tokens ``[1, 2, k, C]``: entry 0 for each sequence's first frame, entry 1 for the rest."""
    first = tokens[:, :1].expand(batch, 1, *tokens.shape[2:])
    rest = tokens[:, 1:].expand(batch, frames - 1, *tokens.shape[2:])
    return torch.cat((first, rest), dim=1).reshape(batch * frames, *tokens.shape[2:])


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
        depth = self.config.depth
        if not -depth <= layer < depth:
            raise TeacherError(f"layer {layer} out of range for a teacher of depth {depth}")
        frame_out, global_out = next(islice(self._layers(images), layer % depth, None))
        return torch.cat((frame_out, global_out), dim=-1)

    def _layers(self, images: torch.Tensor) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        """Each layer's (frame-attention, global-attention) tokens ``[B, S, 5 + h*w, C]``, computed as consumed."""
        if images.ndim != 5 or images.shape[2] != 3:
            raise TeacherError(f"expected images [B, S, 3, H, W], got {list(images.shape)}")
        batch, frames, _, height, width = images.shape
        patch = self.config.patch_size
        if height % patch or width % patch:
            raise TeacherError(f"image height and width must be multiples of {patch}, got {height}x{width}")
        # Normalised in the input's precision, then given to the network in its weights' (bf16 weights take bf16).
        # Neither the normalised images nor the patch embedding's output (of which the patch tokens are a view) is
        # bound to a name: each is freed once used, rather than held through all the blocks.
        tokens = torch.cat(
            (
                _first_frame_apart(self.camera_token, batch, frames),
                _first_frame_apart(self.register_token, batch, frames),
                self.patch_embed(
                    imagenet_normalize(images).reshape(batch * frames, 3, height, width).to(self.camera_token.dtype)
                ),
            ),
            dim=1,
        )
        n_tokens, dim = tokens.shape[1], tokens.shape[2]
        frame_rope: RopeTables | None = None
        global_rope: RopeTables | None = None
        if self.rope is not None:
            positions = token_positions(height // patch, width // patch, self.patch_start_idx, tokens.device)
            frame_rope = self.rope.tables(positions, dim // self.config.num_heads).to(tokens.dtype)
            # A global block sees the S frames of a sequence one after another, each with the same positions.
            global_rope = RopeTables(*(table.repeat(frames, 1) for table in frame_rope))

        for frame_block, global_block in zip(self.frame_blocks, self.global_blocks, strict=True):
            tokens = frame_block(tokens.reshape(batch * frames, n_tokens, dim), pos=frame_rope)
            frame_out = tokens.reshape(batch, frames, n_tokens, dim)
            tokens = global_block(tokens.reshape(batch, frames * n_tokens, dim), pos=global_rope)
            yield frame_out, tokens.reshape(batch, frames, n_tokens, dim)
            # Whoever wanted this layer has it now: not kept alive through the next layer's frame block.
            del frame_out
