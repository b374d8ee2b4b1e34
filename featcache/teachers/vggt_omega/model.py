"""VGGT-Ω's aggregator (facebookresearch/vggt-omega ``Aggregator``), the heads left out: a DINOv3 ViT/16 patch
embedding, then per block a frame block and an inter-frame block, the latter over all tokens of all frames
("global attention") or only over their camera and register tokens ("register attention")."""

from __future__ import annotations

from collections.abc import Iterator
from itertools import islice

import torch
from torch import nn

from featcache.errors import TeacherError
from featcache.teachers.common.dinov2 import PatchConv, imagenet_normalize
from featcache.teachers.common.tokens import first_frame_apart
from featcache.teachers.vggt_omega.config import DinoV3Config, VGGTOmegaConfig
from featcache.teachers.vggt_omega.layers import HalfRotation, RopeEmbedding, omega_block

__all__ = ["DinoV3PatchEmbed", "VGGTOmegaAggregator"]


class DinoV3PatchEmbed(nn.Module):
    """DINOv3 ViT: ``[N, 3, H, W]`` normalised pixels → ``[N, h*w, D]`` final-normed patch tokens
    (``x_norm_patchtokens``).

    Unlike DINOv2 (``featcache.teachers.dinov2.DinoV2ViT``): no absolute position embedding (RoPE in every block
    instead), 4 "storage" tokens where DINOv2 has registers, and LayerNorm eps 1e-5 as VGGT-Ω builds it.
    Upstream adds ``0 * mask_token`` to the cls token (the mask token has no other use at inference): the same
    numbers as the cls token alone, so it is kept only as a checkpoint tensor."""

    def __init__(self, vit: DinoV3Config, patch_size: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.prefix = vit.prefix_tokens
        dim = vit.embed_dim
        self.patch_embed = PatchConv(patch_size, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.storage_tokens = nn.Parameter(torch.zeros(1, vit.n_storage_tokens, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim))
        self.rope_embed = RopeEmbedding(dim // vit.num_heads, vit.rope_base)
        rotation = HalfRotation()
        self.blocks = nn.ModuleList(
            omega_block(dim, vit.num_heads, vit.mlp_ratio, vit.norm_eps, vit.qk_norm, rotation)
            for _ in range(vit.depth)
        )
        self.norm = nn.LayerNorm(dim, eps=vit.norm_eps)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        n, _, height, width = pixels.shape
        x = self.patch_embed(pixels)
        x = torch.cat((self.cls_token.expand(n, -1, -1), self.storage_tokens.expand(n, -1, -1), x), dim=1)
        rope = self.rope_embed.tables(height // self.patch_size, width // self.patch_size, self.prefix)
        for block in self.blocks:
            x = block(x, pos=rope)
        return self.norm(x)[:, self.prefix :]


class VGGTOmegaAggregator(nn.Module):
    """``[B, S, 3, H, W]`` RGB in [0, 1] (H, W multiples of 16) → one ``[B, S, 17 + h*w, 2D]`` tensor per cached
    layer (``config.cached_layer_indices``, in order): that block's frame-block tokens beside its inter-frame-block
    tokens. Upstream returns a list of ``depth`` entries with ``None`` for the layers it does not cache; here only
    the cached ones. ``layer_output`` gives any one block's output, computing no block after it.

    Per frame the tokens are ``[camera, 16 registers, patches]``; the camera and register tokens have one entry for
    each sequence's first frame and one for every other frame, as VGGT's (``first_frame_apart``). Unlike VGGT, the
    RoPE is DINOv3's (``featcache.teachers.vggt_omega.layers``) and the inter-frame blocks have none: they see no
    positions at all."""

    def __init__(self, config: VGGTOmegaConfig) -> None:
        super().__init__()
        self.config = config
        dim = config.embed_dim
        self.patch_embed = DinoV3PatchEmbed(config.patch_embed, config.patch_size)
        self.rope_embed = RopeEmbedding(dim // config.num_heads, config.rope_base)
        rotation = HalfRotation()

        def blocks(rope: HalfRotation | None) -> nn.ModuleList:
            return nn.ModuleList(
                omega_block(dim, config.num_heads, config.mlp_ratio, config.norm_eps, config.qk_norm, rope)
                for _ in range(config.depth)
            )

        self.frame_blocks = blocks(rotation)
        self.inter_frame_blocks = blocks(None)
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, dim))
        self.register_token = nn.Parameter(torch.randn(1, 2, config.num_register_tokens, dim))
        self.patch_start_idx = config.patch_start_idx
        self._register_attention = frozenset(config.register_attention_block_indices)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        cached = self.config.cached_layer_indices
        layers = islice(self._layers(images), cached[-1] + 1)
        return [torch.cat(pair, dim=-1) for i, pair in enumerate(layers) if i in cached]

    def layer_output(self, images: torch.Tensor, layer: int) -> torch.Tensor:
        """Block ``layer``'s output (counted from 0, or from the end when negative: -1 is the last block)."""
        depth = self.config.depth
        if not -depth <= layer < depth:
            raise TeacherError(f"layer {layer} out of range for a VGGT-Omega of depth {depth}")
        return torch.cat(next(islice(self._layers(images), layer % depth, None)), dim=-1)

    def _layers(self, images: torch.Tensor) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        """Each block's (frame-block, inter-frame-block) tokens ``[B, S, 17 + h*w, D]``, computed as consumed."""
        if images.ndim != 5 or images.shape[2] != 3:
            raise TeacherError(f"expected images [B, S, 3, H, W], got {list(images.shape)}")
        batch, frames, _, height, width = images.shape
        patch = self.config.patch_size
        if height % patch or width % patch:
            raise TeacherError(f"image height and width must be multiples of {patch}, got {height}x{width}")
        special = self.patch_start_idx
        pixels = imagenet_normalize(images).reshape(batch * frames, 3, height, width).to(self.camera_token.dtype)
        tokens = torch.cat(
            (
                first_frame_apart(self.camera_token, batch, frames),
                first_frame_apart(self.register_token, batch, frames),
                self.patch_embed(pixels),
            ),
            dim=1,
        )
        del pixels
        n_tokens, dim = tokens.shape[1:]
        rope = self.rope_embed.tables(height // patch, width // patch, special)
        for i, (frame_block, inter_block) in enumerate(zip(self.frame_blocks, self.inter_frame_blocks, strict=True)):
            tokens = frame_block(tokens, pos=rope)
            frame_out = tokens.reshape(batch, frames, n_tokens, dim)
            if i in self._register_attention:
                # Register attention: the camera and register tokens of all S frames attend to each other; the
                # patch tokens pass unchanged.
                shared = inter_block(tokens[:, :special].reshape(batch, frames * special, dim))
                tokens = torch.cat((shared.reshape(batch * frames, special, dim), tokens[:, special:]), dim=1)
            else:
                tokens = inter_block(tokens.reshape(batch, frames * n_tokens, dim))
                tokens = tokens.reshape(batch * frames, n_tokens, dim)
            yield frame_out, tokens.reshape(batch, frames, n_tokens, dim)
            del frame_out
