"""The DINOv2 ViT with registers (facebookresearch/dinov2), shared by the teachers that embed pixels with it.

VGGT and Pi3 turn pixels into patch tokens with a ViT-L/14 of this design, and UniVLA's latent action model reads
frames through ``dinov2_vitb14_reg``; all are built here, under the parameter names of the published checkpoints.
The transformer block is DINOv2's; VGGT and Pi3 reuse it for their own frame-wise and global blocks, with the
query/key norms and the rotary embedding they add.

All of them resize the 518-px position embedding the same way when the input is another size (bicubic, with
antialias, to exactly the new grid: DINOv2's ``interpolate_antialias=True, interpolate_offset=0``), so that is the
one interpolation implemented; the original DINOv2 models without registers (offset 0.1, no antialias) are not.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "Attention",
    "Block",
    "DinoV2ViT",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "LayerScale",
    "Mlp",
    "PatchConv",
    "imagenet_normalize",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def imagenet_normalize(images: torch.Tensor) -> torch.Tensor:
    """RGB in [0, 1] on axis -3 → normalised with ImageNet's mean and std, as DINOv2 was trained to see it."""
    mean = torch.tensor(IMAGENET_MEAN, device=images.device, dtype=images.dtype).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=images.device, dtype=images.dtype).view(3, 1, 1)
    # In place on the difference, so one image-sized temporary is live rather than two; the same numbers.
    return (images - mean).div_(std)


class Attention(nn.Module):
    """Multi-head self-attention with one fused ``qkv`` projection.

    ``qk_norm`` and ``rope`` (a module mapping ``(q or k, positions)`` to the rotated tensor) are VGGT's
    additions; DINOv2 itself uses neither.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        qk_norm: bool = False,
        norm_eps: float = 1e-5,
        rope: nn.Module | None = None,
    ) -> None:
        super().__init__()
        self.num_heads = num_heads
        head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.q_norm = nn.LayerNorm(head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)
        self.rope = rope

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        batch, tokens, dim = x.shape
        qkv = self.qkv(x).reshape(batch, tokens, 3, self.num_heads, dim // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None:
            q, k = self.rope(q, pos), self.rope(k, pos)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(batch, tokens, dim))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_value: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init_value))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Block(nn.Module):
    """Pre-norm transformer block with layer scale.

    DINOv2 uses LayerNorm eps 1e-6; VGGT's own frame/global blocks use torch's default 1e-5. Both are kept, since
    the published weights were trained with them.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float,
        norm_eps: float,
        qk_norm: bool = False,
        rope: nn.Module | None = None,
        init_value: float = 0.01,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qk_norm=qk_norm, rope=rope)
        self.ls1 = LayerScale(dim, init_value)
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_value)

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pos=pos))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchConv(nn.Module):
    def __init__(self, patch_size: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoV2ViT(nn.Module):
    """DINOv2 ViT with registers: ``[N, 3, H, W]`` normalised pixels → ``[N, h*w, dim]`` final-normed patch tokens.

    The output is DINOv2's ``forward_features(x)["x_norm_patchtokens"]``. ``layer_scale_init`` only matters for
    a randomly initialised model (DINOv2's hub models start at 1e-5, VGGT's at 1.0).
    """

    def __init__(
        self,
        embed_dim: int,
        depth: int,
        num_heads: int,
        mlp_ratio: float,
        *,
        img_size: int,
        patch_size: int,
        num_register_tokens: int,
        layer_scale_init: float,
    ) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.num_register_tokens = num_register_tokens
        self.patch_embed = PatchConv(patch_size, embed_dim)
        side = img_size // patch_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + side * side, embed_dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, embed_dim))
        # Unused at inference, but part of the published checkpoints.
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim), requires_grad=False)
        self.blocks = nn.ModuleList(
            Block(embed_dim, num_heads, mlp_ratio, norm_eps=1e-6, init_value=layer_scale_init) for _ in range(depth)
        )
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)

    def _position_embedding(self, rows: int, cols: int) -> torch.Tensor:
        trained = self.pos_embed.shape[1] - 1
        if rows * cols == trained and rows == cols:
            return self.pos_embed
        side = math.isqrt(trained)
        pos = self.pos_embed.float()
        patch_pos = pos[:, 1:].reshape(1, side, side, -1).permute(0, 3, 1, 2)
        patch_pos = F.interpolate(patch_pos, size=(rows, cols), mode="bicubic", antialias=True)
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, rows * cols, -1)
        return torch.cat((pos[:, :1], patch_pos), dim=1).to(self.pos_embed.dtype)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        n, _, height, width = images.shape
        x = self.patch_embed(images)
        x = torch.cat((self.cls_token.expand(n, -1, -1), x), dim=1)
        x = x + self._position_embedding(height // self.patch_size, width // self.patch_size)
        x = torch.cat((x[:, :1], self.register_tokens.expand(n, -1, -1), x[:, 1:]), dim=1)
        for block in self.blocks:
            x = block(x)
        return self.norm(x)[:, 1 + self.num_register_tokens :]
