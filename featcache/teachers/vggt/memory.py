"""How many windows fit the device: the teacher's activation memory, estimated from the model's shapes.

Inference keeps nothing for a backward pass, so a forward pass's memory is the largest set of tensors alive at one
moment inside one block, for every frame of the batch at once: it grows linearly with the batch, and with
``scaled_dot_product_attention``'s fused kernels (flash / memory-efficient on CUDA, the tiled kernel on the CPU) no
``tokens x tokens`` attention matrix is ever made, so a window of S frames costs S frames' memory. The counts below
were checked against the live tensors of a VGGT-1B forward traced with ``FakeTensorMode`` (shapes only, no compute)
on the CPU: 34.9 MiB per 518x518 frame in bf16, 66 MiB in fp32, equal to this estimate within 1 %. CUDA autocast,
whose casts differ from the CPU's, could not be traced here; its counts follow its policy (LayerNorm in float32,
matmuls and attention in bf16). Workspaces, allocator fragmentation and the CUDA context are not counted.
"""

from __future__ import annotations

from featcache.teachers.common.settings import Precision
from featcache.teachers.vggt.config import VGGTConfig, patch_grid

__all__ = ["activation_bytes_per_frame"]

# Bytes per element of the residual stream, of LayerNorm outputs (q/k norm and RoPE included: RoPE runs in the
# tokens' dtype) and of matmul outputs (linear layers, attention).
_ELEMENT_BYTES: dict[Precision, tuple[int, int, int]] = {
    "fp32": (4, 4, 4),
    "bf16": (2, 2, 2),
    "bf16-autocast": (4, 4, 2),
}


def activation_bytes_per_frame(config: VGGTConfig, frame_hw: tuple[int, int], precision: Precision) -> int:
    """Peak activation bytes of one ``frame_hw`` (height, width) frame in a forward pass, before VGGT's crop."""
    rows, cols = patch_grid(config, frame_hw)
    # Camera + registers before the patches in the aggregator; class token + registers in the patch embedding.
    tokens = rows * cols + config.patch_start_idx
    residual, norm, matmul = _ELEMENT_BYTES[precision]
    mlp_ratio = max(config.mlp_ratio, config.patch_embed.mlp_ratio)
    # Attention: the block's input, norm1's output, qkv (3 widths), q and k normed, q rotated, and RoPE's two
    # temporaries while k is rotated.
    attention = residual + 6 * norm + 3 * matmul
    # MLP: the block's input, the residual after attention, norm2's output, fc1's output and GELU's (mlp_ratio
    # widths each).
    mlp = 2 * residual + norm + 2 * mlp_ratio * matmul
    # The frame's pixels: as uint8 and in [0, 1] as float32 throughout; while being normalised, also the normalised
    # float32 copy and its cast to bf16 (bf16 weights); in the blocks, the normalised copy in the weights' dtype.
    pixels = rows * config.patch_size * cols * config.patch_size * 3
    weights = 2 if precision == "bf16" else 4
    normalising = pixels * (1 + 4 + 4 + (2 if precision == "bf16" else 0))
    blocks = int(tokens * config.embed_dim * max(attention, mlp)) + pixels * (1 + 4 + weights)
    return max(normalising, blocks)
