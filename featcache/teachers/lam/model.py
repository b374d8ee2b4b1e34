"""UniVLA's task-centric latent action model, as far as ``vq_encode`` (labelling frame pairs) needs it.

``ControllableDINOLatentActionModel`` (OpenDriveLab/UniVLA, ``latent_action_model/genie/modules/lam.py``) reads
both frames of a pair with a frozen DINOv2 ViT-B/14 with registers, puts four task-centric ("controllable") and four
task-irrelevant ("uncontrollable") query tokens before each frame's patch tokens, runs a spatio-temporal encoder
over them, and quantises the second frame's four task-centric outputs against its codebook (16 codes): those four
codes are the latent action. Modules and parameters are named as in its checkpoint. The task-irrelevant queries are
kept, since they take part in the encoder's attention; the decoder and the task-irrelevant outputs are left out,
since the codes do not depend on them.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import torch
from torch import nn

from featcache.errors import TeacherError
from featcache.teachers.common.dinov2 import DinoV2ViT, imagenet_normalize
from featcache.teachers.common.frozen import frozen_random
from featcache.teachers.lam.config import FRAME_SIZE, NUM_CODES, LAMConfig

__all__ = ["FRAME_SIZE", "LatentActionModel", "LatentActions", "NUM_CODES", "random_lam"]

DINO_DIM = 768  # dinov2_vitb14_reg
DINO_HEADS = 12
DINO_IMG_SIZE = 518  # the size its position embedding was trained at
DINO_REGISTERS = 4
DINO_LAYER_SCALE_INIT = 1e-5  # the hub model's; only a randomly initialised model would see it


@dataclass(frozen=True)
class LatentActions:
    """What ``vq_encode`` gives for ``B`` frame pairs (UniVLA's output keys of the same names).

    ``patches``: ``[B, 2, 256, 768]`` DINOv2 ``x_norm_patchtokens`` of both frames. ``emb``: ``[B, 4, latent_dim]``
    the task-centric vectors before quantisation. ``indices``: ``[B, 4]`` int64, their nearest codes, in order.
    """

    patches: torch.Tensor
    emb: torch.Tensor
    indices: torch.Tensor


def _sinusoidal_positions(length: int, dim: int, device: torch.device) -> torch.Tensor:
    """UniVLA's ``PositionalEncoding`` table ``[length, dim]``, made on the input's device (upstream moves it to
    ``.cuda()``); the arithmetic is upstream's, in the same order, so the values are the same."""
    position = torch.arange(0, length, device=device).float().unsqueeze(1)
    div_term = torch.exp(torch.arange(0, dim, 2, device=device).float() * -(math.log(10000.0) / dim))
    table = torch.zeros(length, dim, device=device)
    table[:, 0::2] = torch.sin(position * div_term)
    table[:, 1::2] = torch.cos(position * div_term)
    return table


class SelfAttention(nn.Module):
    """Multi-head attention with separate bias-free q/k/v projections (UniVLA's ``SelfAttention``).

    The softmax is written out as upstream writes it (scores scaled after the product, future positions set to
    -inf when causal) rather than left to ``scaled_dot_product_attention``: the codes are discrete, so the vectors
    they are chosen from should follow UniVLA's arithmetic as closely as possible. On the CPU this gives the
    reference's task-centric vectors bit for bit; the fused kernel was 7e-7 (relative) away. Upstream's output
    dropout (0, inactive in eval) is left out; ``to_out`` stays a sequence so the projection keeps its checkpoint
    name ``to_out.0``.
    """

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.to_q = nn.Linear(dim, dim, bias=False)
        self.to_k = nn.Linear(dim, dim, bias=False)
        self.to_v = nn.Linear(dim, dim, bias=False)
        self.to_out = nn.Sequential(nn.Linear(dim, dim))

    def forward(self, x: torch.Tensor, causal: bool) -> torch.Tensor:
        batch, tokens, dim = x.shape
        q, k, v = (
            proj(x).reshape(batch, tokens, self.num_heads, dim // self.num_heads).transpose(1, 2)
            for proj in (self.to_q, self.to_k, self.to_v)
        )
        scores = q @ k.transpose(-2, -1) * self.scale
        if causal:
            future = torch.ones(tokens, tokens, dtype=torch.bool, device=x.device).triu(diagonal=1)
            scores = scores.masked_fill(future, float("-inf"))
        out = scores.softmax(dim=-1) @ v
        return self.to_out(out.transpose(1, 2).reshape(batch, tokens, dim))


class SpatioTemporalBlock(nn.Module):
    """Attention over each frame's tokens, then causal attention over time at each token position, then an MLP."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.spatial_attn = SelfAttention(dim, num_heads)
        self.temporal_attn = SelfAttention(dim, num_heads)
        # Upstream's index 2 is a dropout (0); the linear layers keep their checkpoint names ffn.0 and ffn.3.
        self.ffn = nn.Sequential(
            OrderedDict([("0", nn.Linear(dim, dim * 4)), ("1", nn.GELU()), ("3", nn.Linear(dim * 4, dim))])
        )
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.norm3 = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch, frames, tokens, dim = x.shape
        x = x.reshape(batch * frames, tokens, dim)
        x = x + self.spatial_attn(self.norm1(x), causal=False)
        x = x.reshape(batch, frames, tokens, dim).transpose(1, 2).reshape(batch * tokens, frames, dim)
        x = x + self.temporal_attn(self.norm2(x), causal=True)
        x = x.reshape(batch, tokens, frames, dim).transpose(1, 2)
        return x + self.ffn(self.norm3(x))


class SpatioTemporalEncoder(nn.Module):
    """UniVLA's ``SpatioTemporalTransformer`` as the LAM builds it (causal in time, no output projection)."""

    def __init__(self, in_dim: int, model_dim: int, num_blocks: int, num_heads: int) -> None:
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(in_dim), nn.Linear(in_dim, model_dim), nn.LayerNorm(model_dim))
        self.transformer_blocks = nn.ModuleList(SpatioTemporalBlock(model_dim, num_heads) for _ in range(num_blocks))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, T, S, in_dim]`` → ``[B, T, S, model_dim]``; positions are numbered along S, within each frame."""
        x = self.ffn(x)
        x = x + _sinusoidal_positions(x.shape[2], x.shape[3], x.device)
        for block in self.transformer_blocks:
            x = block(x)
        return x


class VectorQuantizer(nn.Module):
    """A codebook and its nearest-code lookup (UniVLA's ``VectorQuantizer`` at inference)."""

    def __init__(self, num_latents: int, latent_dim: int) -> None:
        super().__init__()
        self.codebook = nn.Embedding(num_latents, latent_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[N, n, latent_dim]`` → ``[N, n]`` indices of the nearest codes (Euclidean, as upstream's ``cdist``)."""
        return torch.cdist(x, self.codebook.weight).argmin(dim=-1)


class LatentActionModel(nn.Module):
    """The parts of ``ControllableDINOLatentActionModel`` that ``vq_encode`` runs, under their checkpoint names."""

    def __init__(self, config: LAMConfig) -> None:
        super().__init__()
        self.config = config
        self.dino_encoder = DinoV2ViT(
            DINO_DIM,
            config.dino_depth,
            DINO_HEADS,
            4.0,
            img_size=DINO_IMG_SIZE,
            patch_size=config.patch_size,
            num_register_tokens=DINO_REGISTERS,
            layer_scale_init=DINO_LAYER_SCALE_INIT,
        )
        self.action_latent = nn.Parameter(torch.empty(1, 1, NUM_CODES, DINO_DIM))
        self.action_latent_controllable = nn.Parameter(torch.empty(1, 1, NUM_CODES, DINO_DIM))
        self.encoder = SpatioTemporalEncoder(DINO_DIM, config.model_dim, config.enc_blocks, config.num_heads)
        self.to_codebook = nn.Linear(config.model_dim, config.latent_dim)
        self.vq_action = VectorQuantizer(config.num_latents, config.latent_dim)

    def frame_patches(self, frames: torch.Tensor) -> torch.Tensor:
        """``[N, 3, 224, 224]`` RGB in [0, 1] → ``[N, 256, 768]`` DINOv2 patch tokens, one frame at a time: a frame
        shared by two pairs is encoded once (``featcache.teachers.lam.spec``)."""
        return self.dino_encoder(imagenet_normalize(frames))

    def encode_pairs(self, patches: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[B, 2, 256, 768]`` patch tokens of frame pairs → (``emb`` ``[B, 4, latent_dim]``, codes ``[B, 4]``)."""
        batch = patches.shape[0]
        queries = (self.action_latent_controllable, self.action_latent)
        tokens = torch.cat([q.expand(batch, 2, -1, -1) for q in queries] + [patches], dim=2)
        encoded = self.encoder(tokens)
        emb = self.to_codebook(encoded[:, 1, :NUM_CODES])
        return emb, self.vq_action(emb)

    def vq_encode(self, videos: torch.Tensor) -> LatentActions:
        """``[B, 2, 3, 224, 224]`` RGB in [0, 1] (frame t, then frame t+k) → the pair's latent action.

        As upstream, the four codes are read from the second frame's task-centric tokens.
        """
        if videos.ndim != 5 or tuple(videos.shape[1:]) != (2, 3, FRAME_SIZE, FRAME_SIZE):
            raise TeacherError(f"expected frame pairs [B, 2, 3, {FRAME_SIZE}, {FRAME_SIZE}], got {list(videos.shape)}")
        batch = videos.shape[0]
        patches = self.frame_patches(videos.reshape(batch * 2, 3, FRAME_SIZE, FRAME_SIZE)).reshape(batch, 2, -1, DINO_DIM)
        emb, indices = self.encode_pairs(patches)
        return LatentActions(patches=patches, emb=emb, indices=indices)


def _redraw(model: LatentActionModel, generator: torch.Generator) -> None:
    for name, parameter in model.named_parameters():
        if "norm" in name and name.endswith("weight"):
            parameter.fill_(1.0)
        elif name == "vq_action.codebook.weight":  # spread like the vectors it quantises
            parameter.normal_(0.0, 0.05, generator=generator)
        else:
            parameter.normal_(0.0, 0.02, generator=generator)


def random_lam(config: LAMConfig, seed: int) -> LatentActionModel:
    """A latent action model of random weights (demos and tests: recorded as not a real teacher), the same for a
    seed in every process; eval mode and frozen like a loaded one."""
    return frozen_random(lambda: LatentActionModel(config), seed, _redraw)
