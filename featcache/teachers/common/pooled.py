"""A geometry teacher's body: one layer's patch tokens of the last frame of a window, from any trunk after its
own resize, pooled to the student's grid (``PooledPatchTeacher``); and the rows of a shard from it
(``teacher_targets``)."""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from featcache.errors import TeacherError, listed
from featcache.teachers.base import refuse_non_finite
from featcache.teachers.common.dinov2 import Block
from featcache.teachers.common.frames import check_grid
from featcache.teachers.common.settings import PRECISIONS, Precision, TargetSpec, check_layer, default_precision

__all__ = ["PooledPatchTeacher", "pool_patch_tokens", "teacher_targets", "to_unit_range"]


def to_unit_range(pixels: torch.Tensor) -> torch.Tensor:
    """uint8 pixels → float32 in [0, 1], as the official preprocessings make them."""
    return pixels.float().div_(255.0)


def pool_patch_tokens(tokens: torch.Tensor, rows: int, cols: int, grid: tuple[int, int]) -> torch.Tensor:
    """``[..., rows*cols, D]`` row-major patch tokens → ``[..., grid_rows*grid_cols, D]`` average-pooled."""
    lead, dim = tokens.shape[:-2], tokens.shape[-1]
    images = tokens.reshape(-1, rows, cols, dim).permute(0, 3, 1, 2)
    pooled = F.adaptive_avg_pool2d(images, grid)
    return pooled.flatten(2).transpose(1, 2).reshape(*lead, grid[0] * grid[1], dim)


class PooledPatchTeacher:
    """Computes teacher targets ``[N, Np, feature_dim]`` for batches of frame windows.

    ``trunk``: the model whose layer outputs are the targets (``layer_output``, ``patch_start_idx``,
    ``config.patch_size``, ``config.depth``, ``config.feature_dim``): VGGT's aggregator, Pi3's trunk. It is moved to
    ``device`` (and, with ``precision="bf16"``, cast to bfloat16) in place. ``resize_frames``: the kind's
    preprocessing, ``[N, H, W, 3]`` uint8 → ``[N, 3, H', W']`` uint8, the trunk's input before the division to
    [0, 1] (on the device). ``resize_on_device``: where given, the same resize on torch tensors, run by ``encode`` on
    the device instead (``--preprocess device``): ``prepare`` then only stacks the decoded uint8 frames, so the CPU
    side of a batch is the decode alone, and the device step is the resize and the network in one call.
    ``precision``: see ``Precision``; by default ``default_precision(device)``. ``compile``: compile the trunk's
    transformer blocks with ``torch.compile`` (the first batches of each shape then take a while; CUDA only pays
    that back).
    """

    def __init__(
        self,
        trunk: Any,
        spec: TargetSpec = TargetSpec(),
        device: str | torch.device = "cpu",
        *,
        resize_frames: Callable[[np.ndarray], torch.Tensor],
        resize_on_device: Callable[[torch.Tensor], torch.Tensor] | None = None,
        precision: Precision | None = None,
        compile: bool = False,
    ) -> None:
        check_layer(spec.layer, trunk.config.depth)
        self.device = torch.device(device)
        self.precision: Precision = precision or default_precision(self.device)
        if self.precision not in PRECISIONS:
            raise TeacherError(f"unknown teacher precision {self.precision!r}; known: {listed(PRECISIONS)}")
        dtype = torch.bfloat16 if self.precision == "bf16" else None  # LayerNorms too: see docs/teacher.md
        self.trunk = trunk.to(device=self.device, dtype=dtype).eval()
        self.spec = spec
        self.resize_frames = resize_frames
        self.resize_on_device = resize_on_device
        self.compiled = compile
        if compile:
            # Each block on its own ("regional compilation"): the 72 blocks share their code, so this compiles about
            # two block graphs (patch-embedding and frame/global) instead of one graph unrolling all 72.
            for module in self.trunk.modules():
                if isinstance(module, Block):
                    module.compile()

    @property
    def feature_dim(self) -> int:
        return self.trunk.config.feature_dim

    def _autocast(self) -> AbstractContextManager:
        if self.precision == "bf16-autocast":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return nullcontext()

    @torch.inference_mode()
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """``[N, T, 3, H, W]`` preprocessed windows (``prepare``'s uint8, or float32 in [0, 1]; with
        ``resize_on_device``, ``prepare``'s ``[N, T, H, W, 3]`` uint8 frames) → ``[N, Np, D]`` float32 targets of each
        window's last frame, on the device."""
        images = images.to(self.device, non_blocking=True)
        if self.resize_on_device is not None:
            n, window = images.shape[:2]
            images = self.resize_on_device(images.reshape(n * window, *images.shape[2:]))
            images = images.reshape(n, window, *images.shape[1:])
        if images.dtype == torch.uint8:
            images = to_unit_range(images)
        patch = self.trunk.config.patch_size
        rows, cols = images.shape[-2] // patch, images.shape[-1] // patch
        check_grid(self.spec.grid, (rows, cols))
        with self._autocast():
            tokens = self.trunk.layer_output(images, self.spec.layer)
        # Pooled on the device, in float32 whatever the precision.
        tokens = tokens[:, -1, self.trunk.patch_start_idx :].float()
        return pool_patch_tokens(tokens, rows, cols, self.spec.grid)

    def prepare(self, windows: np.ndarray) -> torch.Tensor:
        """``[N, T, H, W, 3]`` uint8 RGB windows (T = spec.window) → ``[N, T, 3, H', W']`` uint8 resized, on the CPU
        (pinned where the teacher is on CUDA, so ``encode`` copies it without blocking); with ``resize_on_device``,
        the windows as they are, resized by ``encode``. Needs no device: a worker prepares the next batches while the
        device runs this one."""
        if windows.ndim != 5 or windows.shape[1] != self.spec.window:
            raise TeacherError(f"expected windows [N, {self.spec.window}, H, W, 3], got {list(windows.shape)}")
        if self.resize_on_device is not None:
            images = torch.from_numpy(np.ascontiguousarray(windows))
        else:
            n, window = windows.shape[:2]
            images = self.resize_frames(windows.reshape(n * window, *windows.shape[2:]))
            images = images.reshape(n, window, *images.shape[1:])
        return images.pin_memory() if self.device.type == "cuda" else images

    def targets(self, windows: np.ndarray) -> torch.Tensor:
        """``[N, T, H, W, 3]`` uint8 RGB windows (T = spec.window) → ``[N, Np, D]`` float32 on the CPU."""
        return self.encode(self.prepare(windows)).cpu()


def teacher_targets(
    teacher: PooledPatchTeacher,
    windows: np.ndarray,
    batch_size: int,
    frames: np.ndarray,
    camera: str,
    device_lock: AbstractContextManager = nullcontext(),
) -> np.ndarray:
    """Targets ``[N, Np, D]`` in float16, computed ``batch_size`` windows at a time and checked finite. ``frames``:
    the global frame index of each window, for the error that names the frames at fault.

    Only ``encode`` runs under ``device_lock``: other threads of the worker prepare their batches, convert and write
    their shards meanwhile, so the device is kept busy (docs/distributed.md).
    """
    computed, finite = [], []
    for i in range(0, len(windows), batch_size):
        prepared = teacher.prepare(windows[i : i + batch_size])
        with device_lock:
            encoded = teacher.encode(prepared)
        # Cast and checked on the device: half the bytes to copy back; values beyond float16's range become inf
        # here (rounding as numpy's cast does), and are caught below.
        half = encoded.to(torch.float16)
        finite.append(torch.isfinite(half).flatten(1).all(1).cpu().numpy())
        computed.append(half.cpu().numpy())
    refuse_non_finite(finite, frames, f"teacher output for camera {camera} is not finite (NaN/Inf, or beyond float16's "
                      "range)")  # fmt: skip
    return np.concatenate(computed)
