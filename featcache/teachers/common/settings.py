"""The settings of a geometry teacher's pooled target: one layer's patch tokens of the last frame of a window,
pooled to the student's grid (``TargetSpec``), computed in a precision (``Precision``). Torch-free."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, get_args

from featcache.errors import TeacherError

__all__ = ["PRECISIONS", "Precision", "TargetSpec", "check_layer", "default_precision"]

# fp32: float32 weights and arithmetic (the CPU default; equal to the official model on the reference).
# bf16-autocast: float32 weights under torch.autocast(bfloat16), as the official README runs VGGT (the CUDA default).
# bf16: bfloat16 weights and activations, RoPE angles in float32 (half the weight memory, no per-pass weight casts).
# Part of a store's identity.
Precision = Literal["fp32", "bf16-autocast", "bf16"]
PRECISIONS: tuple[Precision, ...] = get_args(Precision)


def default_precision(device: Any) -> Precision:
    """The precision on ``device`` (a name or a ``torch.device``) where none is asked for."""
    return "bf16-autocast" if str(device).startswith("cuda") else "fp32"


def check_layer(layer: int, depth: int, what: str = "layer") -> None:
    """Refuse a layer index outside ``[-depth, depth)`` (negative ones count from the end)."""
    if not -depth <= layer < depth:
        raise TeacherError(f"{what} {layer} out of range for a teacher of depth {depth}")


@dataclass(frozen=True)
class TargetSpec:
    """Which features make a frame's target.

    ``layer``: index into the trunk's per-layer outputs (-1 = last). ``grid``: the student's patch grid
    (rows, cols); Np = rows*cols. ``window``: frames fed together, ending at the target frame.
    """

    layer: int = -1
    grid: tuple[int, int] = (16, 16)
    window: int = 1

    def __post_init__(self) -> None:
        if self.window < 1:
            raise TeacherError(f"window must be >= 1, got {self.window}")
        if len(self.grid) != 2 or min(self.grid) < 1:
            raise TeacherError(f"grid must be two positive sizes, got {self.grid}")

    @property
    def num_patches(self) -> int:
        return self.grid[0] * self.grid[1]
