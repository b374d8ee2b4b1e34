"""UniVLA's action decoder: from the LLM's last-layer hidden states to a chunk of continuous actions.

As UniVLA post-trains it on LIBERO (``ActionDecoder`` in ``vla-scripts/finetune_libero.py``, its blocks in
``prismatic/models/policy/transformer_utils.py``): ``visual_pool``, a multi-head attention pooling (MAP) block with
one learned query, pools the visual states; its output is added to the query of ``latent_action_pool``, which pools
the states at the four latent-action tokens; a Linear and a Tanh make the ``[window, action_dim]`` chunk. The
state-dict keys are UniVLA's (``visual_pool.*``, ``latent_action_pool.*``, ``proj.0.*``), so its evaluation loads
what this saves, and this loads what UniVLA saved. At UniVLA's sizes (4096 → 512, 8 heads, 12 × 7) it has
12,640,340 parameters.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import torch
from torch import nn

from glad_train.errors import CheckpointError

__all__ = ["ActionDecoder", "load_action_decoder"]

HEAD_WIDTH = 64  # UniVLA's heads: hidden width / 64 (512 → 8)
MLP_RATIO = 4


class RMSNorm(nn.Module):
    """UniVLA's: ``x / max(||x|| / sqrt(d), 1e-8) · g``."""

    def __init__(self, dim: int, eps: float = 1e-8) -> None:
        super().__init__()
        self.scale, self.eps = dim**-0.5, eps
        self.g = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        norm = torch.norm(x, dim=-1, keepdim=True) * self.scale
        return x / norm.clamp(min=self.eps) * self.g


class SwishGLU(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.project = nn.Linear(dim, 2 * hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        projected, gate = self.project(x).chunk(2, dim=-1)
        return projected * nn.functional.silu(gate)


class MAPAttention(nn.Module):
    """Queries attend to the pooled tokens; q and kv without bias, k the first half of kv."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.scale = (dim // heads) ** -0.5
        self.q = nn.Linear(dim, dim, bias=False)
        self.kv = nn.Linear(dim, 2 * dim, bias=False)
        self.proj = nn.Linear(dim, dim)

    def forward(self, queries: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        (batch, count, dim), width = queries.shape, queries.shape[-1] // self.heads
        q = self.q(queries).reshape(batch, count, self.heads, width).transpose(1, 2)
        k, v = self.kv(tokens).reshape(batch, tokens.shape[1], 2, self.heads, width).permute(2, 0, 3, 1, 4)
        weights = (q @ k.transpose(-2, -1) * self.scale).softmax(dim=-1)
        return self.proj((weights @ v).transpose(1, 2).reshape(batch, count, dim))


class MAPBlock(nn.Module):
    """One learned query (plus ``init_embed``) pools ``tokens`` projected to ``dim``; post-norm attention and MLP."""

    def __init__(self, input_dim: int, dim: int, heads: int) -> None:
        super().__init__()
        self.projection = nn.Linear(input_dim, dim)
        self.latents = nn.Parameter(torch.randn(1, dim) * 0.02)
        self.attn_norm = RMSNorm(dim)
        self.attn = MAPAttention(dim, heads)
        self.mlp_norm = RMSNorm(dim)
        self.mlp = nn.Sequential(SwishGLU(dim, MLP_RATIO * dim), nn.Linear(MLP_RATIO * dim, dim))

    def forward(self, tokens: torch.Tensor, init_embed: torch.Tensor | None = None) -> torch.Tensor:
        query = self.latents.expand(tokens.shape[0], -1, -1)
        if init_embed is not None:
            query = query + init_embed.unsqueeze(1)
        query = self.attn_norm(query + self.attn(query, self.projection(tokens)))
        return self.mlp_norm(query + self.mlp(query)).squeeze(1)


class ActionDecoder(nn.Module):
    """``forward(latent_action_states [B, 4, vis_dim], visual_states [B, Nv, vis_dim])`` → ``[B, window,
    action_dim]`` in [-1, 1]."""

    def __init__(self, vis_dim: int, hidden_dim: int = 512, window: int = 12, action_dim: int = 7) -> None:
        super().__init__()
        if hidden_dim % HEAD_WIDTH:
            raise ValueError(f"the decoder's hidden width must be a multiple of {HEAD_WIDTH}, got {hidden_dim}")
        heads = hidden_dim // HEAD_WIDTH
        self.window, self.action_dim = window, action_dim
        self.latent_action_pool = MAPBlock(vis_dim, hidden_dim, heads)
        self.visual_pool = MAPBlock(vis_dim, hidden_dim, heads)
        self.proj = nn.Sequential(nn.Linear(hidden_dim, window * action_dim), nn.Tanh())

    def forward(self, latent_action_states: torch.Tensor, visual_states: torch.Tensor) -> torch.Tensor:
        visual = self.visual_pool(visual_states)
        pooled = self.latent_action_pool(latent_action_states, init_embed=visual)
        return self.proj(pooled).reshape(-1, self.window, self.action_dim)


def load_action_decoder(path: str | Path, window: int = 12) -> ActionDecoder:
    """The decoder a ``torch.save(decoder.state_dict())`` file holds (UniVLA's ``action_decoder.pt``), its widths
    read from the file; strict: a missing or foreign key is named. ``window``: the actions per chunk (the action
    dimension is the output's width divided by it)."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, ValueError, pickle.UnpicklingError) as err:
        raise CheckpointError(f"cannot read the action decoder {path}: {' '.join(str(err).split())}") from None
    try:
        hidden_dim, vis_dim = state["visual_pool.projection.weight"].shape
        outputs = state["proj.0.weight"].shape[0]
    except (KeyError, TypeError, AttributeError):
        raise CheckpointError(f"{path} is not an action decoder's state dict (no visual_pool.projection.weight "
                              "or proj.0.weight)") from None  # fmt: skip
    if outputs % window:
        raise CheckpointError(f"{path}: {outputs} outputs are not {window} actions of one width")
    try:
        decoder = ActionDecoder(vis_dim, hidden_dim, window, outputs // window)
    except ValueError as err:
        raise CheckpointError(f"{path}: {err}") from None
    expected = decoder.state_dict()
    missing, foreign = sorted(expected.keys() - state.keys()), sorted(state.keys() - expected.keys())
    if missing or foreign:
        raise CheckpointError(f"{path}: " + "; ".join(
            part for part in (missing and f"lacks {', '.join(missing)}", foreign and f"holds foreign {', '.join(foreign)}")
            if part
        ))  # fmt: skip
    misshapen = [f"{key} {tuple(state[key].shape)} (expected {tuple(v.shape)})" for key, v in expected.items()
                 if state[key].shape != v.shape]  # fmt: skip
    if misshapen:
        raise CheckpointError(f"{path}: tensors of another shape: {', '.join(misshapen)}")
    decoder.load_state_dict(state)
    return decoder
