"""VGGT's own preprocessing (``load_and_preprocess_images``, crop mode) for uint8 RGB frames."""

from __future__ import annotations

import numpy as np
import torch
from PIL import Image

from featcache.crop import CROP_518, TARGET_WIDTH, resized_height
from featcache.resample import pillow_resize
from featcache.teachers.common.pooled import to_unit_range

__all__ = ["PREPROCESSING", "preprocess_frame", "preprocess_frames", "resize_frames", "resize_frames_on_device"]

PREPROCESSING = CROP_518.id  # recorded in a store's provenance


def resize_frame(frame: np.ndarray) -> torch.Tensor:
    """``[H, W, 3]`` uint8 RGB → ``[3, H', W']`` uint8: VGGT's resize and crop, before the conversion to [0, 1].

    Kept in uint8 (a quarter of the bytes) until it reaches the teacher's device: dividing there gives the same
    float32 values, since IEEE division is correctly rounded everywhere."""
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"expected an [H, W, 3] uint8 RGB frame, got {frame.dtype} {list(frame.shape)}")
    height, width = frame.shape[:2]
    new_height = resized_height(height, width)
    image = Image.fromarray(frame).resize((TARGET_WIDTH, new_height), Image.Resampling.BICUBIC)
    pixels = torch.from_numpy(np.asarray(image).copy()).permute(2, 0, 1)
    if new_height > TARGET_WIDTH:
        top = (new_height - TARGET_WIDTH) // 2
        pixels = pixels[:, top : top + TARGET_WIDTH]
    return pixels


def preprocess_frame(frame: np.ndarray) -> torch.Tensor:
    """``[H, W, 3]`` uint8 RGB → ``[3, H', W']`` float32 in [0, 1]."""
    return to_unit_range(resize_frame(frame))


def resize_frames(frames: np.ndarray) -> torch.Tensor:
    """``[N, H, W, 3]`` uint8 → ``[N, 3, H', W']`` uint8."""
    return torch.stack([resize_frame(frame) for frame in frames])


def preprocess_frames(frames: np.ndarray) -> torch.Tensor:
    """``[N, H, W, 3]`` uint8 → ``[N, 3, H', W']`` float32."""
    return to_unit_range(resize_frames(frames))


def resize_frames_on_device(frames: torch.Tensor) -> torch.Tensor:
    """``[N, H, W, 3]`` uint8 on any device → ``[N, 3, H', W']`` uint8 there: ``resize_frames``' values exactly (the
    same Pillow bicubic arithmetic, featcache.resample), then the same crop."""
    height, width = frames.shape[1:3]
    new_height = resized_height(height, width)
    pixels = pillow_resize(frames, (TARGET_WIDTH, new_height), "bicubic")
    if new_height > TARGET_WIDTH:
        top = (new_height - TARGET_WIDTH) // 2
        pixels = pixels[:, :, top : top + TARGET_WIDTH]
    return pixels
