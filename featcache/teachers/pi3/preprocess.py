"""Pi3's own preprocessing (``pi3/utils/basic.py`` ``load_images_as_tensor``): every frame resized, Pillow LANCZOS,
to the largest multiples of 14 whose product stays under 255,000 pixels, keeping the aspect ratio as upstream's
loop does (256×256 → 504×504, 480×640 → 434×574), then /255. Torch is needed only for the tensors."""

from __future__ import annotations

import math

import numpy as np
import torch
from PIL import Image

from featcache.crop import RESIZE_255000PX
from featcache.resample import pillow_resize

__all__ = ["PIXEL_LIMIT", "PREPROCESSING", "preprocess_frame", "resize_frames", "resize_frames_on_device", "target_size"]

PREPROCESSING = RESIZE_255000PX.id  # recorded in a store's provenance
PIXEL_LIMIT = 255_000
PATCH = 14


def target_size(height: int, width: int) -> tuple[int, int]:
    """(height, width) Pi3 resizes a ``height``×``width`` frame to."""
    scale = math.sqrt(PIXEL_LIMIT / (width * height))
    target_w, target_h = width * scale, height * scale
    k, m = round(target_w / PATCH), round(target_h / PATCH)
    while (k * PATCH) * (m * PATCH) > PIXEL_LIMIT:
        if k / m > target_w / target_h:
            k -= 1
        else:
            m -= 1
    return max(1, m) * PATCH, max(1, k) * PATCH


def _resize(frame: np.ndarray) -> torch.Tensor:
    """``[H, W, 3]`` uint8 RGB → ``[3, H', W']`` uint8, resized as Pi3 resizes (kept uint8 until the device)."""
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"expected an [H, W, 3] uint8 RGB frame, got {frame.dtype} {list(frame.shape)}")
    height, width = target_size(*frame.shape[:2])
    image = Image.fromarray(frame).resize((width, height), Image.Resampling.LANCZOS)
    return torch.from_numpy(np.asarray(image).copy()).permute(2, 0, 1)


def resize_frames(frames: np.ndarray) -> torch.Tensor:
    """``[N, H, W, 3]`` uint8 → ``[N, 3, H', W']`` uint8."""
    return torch.stack([_resize(frame) for frame in frames])


def preprocess_frame(frame: np.ndarray) -> torch.Tensor:
    """``[H, W, 3]`` uint8 RGB → ``[3, H', W']`` float32 in [0, 1], as ``load_images_as_tensor`` gives it."""
    return _resize(frame).float().div_(255.0)


def resize_frames_on_device(frames: torch.Tensor) -> torch.Tensor:
    """``[N, H, W, 3]`` uint8 on any device → ``[N, 3, H', W']`` uint8 there: ``resize_frames``' values exactly (the
    same Pillow LANCZOS arithmetic, featcache.resample)."""
    height, width = target_size(*frames.shape[1:3])
    return pillow_resize(frames, (width, height), "lanczos")
