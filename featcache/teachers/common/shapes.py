"""Checkpoint tensor shapes of the transformer block the geometry trunks share, known without building it (or
importing torch)."""

from __future__ import annotations

__all__ = ["block_shapes"]


def block_shapes(prefix: str, dim: int, mlp_ratio: float, qk_norm_dim: int | None) -> dict[str, tuple[int, ...]]:
    """A pre-norm transformer block with layer scale (``featcache.teachers.common.dinov2.Block``)."""
    hidden = int(dim * mlp_ratio)
    shapes = {
        "norm1.weight": (dim,), "norm1.bias": (dim,),
        "attn.qkv.weight": (3 * dim, dim), "attn.qkv.bias": (3 * dim,),
        "attn.proj.weight": (dim, dim), "attn.proj.bias": (dim,),
        "ls1.gamma": (dim,),
        "norm2.weight": (dim,), "norm2.bias": (dim,),
        "mlp.fc1.weight": (hidden, dim), "mlp.fc1.bias": (hidden,),
        "mlp.fc2.weight": (dim, hidden), "mlp.fc2.bias": (dim,),
        "ls2.gamma": (dim,),
    }  # fmt: skip
    if qk_norm_dim is not None:
        for norm in ("q_norm", "k_norm"):
            shapes |= {f"attn.{norm}.weight": (qk_norm_dim,), f"attn.{norm}.bias": (qk_norm_dim,)}
    return {prefix + key: shape for key, shape in shapes.items()}
