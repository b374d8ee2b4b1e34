"""VGGT-Ω's own preprocessing (``vggt_omega/utils/load_fn.py`` ``load_and_preprocess_images``) of one uint8 RGB
frame: an extreme aspect ratio centre-cropped to 1:2 or 2:1, then a Pillow bicubic resize to multiples of 16,
``"balanced"`` (about (R/16)² patches, upstream's default) or ``"max_size"`` (the longer side R), then /255.

Unlike VGGT's crop mode (``featcache.teachers.vggt.preprocess``: width always 518, height cropped to 518) the
whole frame is kept for aspect ratios in [0.5, 2], and a frame already at the target size is not resampled at all
(Pillow returns it unchanged): a 256×256 frame at resolution 256 is its pixels / 255.
"""

from __future__ import annotations

import math
from typing import Literal, get_args

import numpy as np
import torch
from PIL import Image

from featcache.errors import TeacherError
from featcache.teachers.common.pooled import to_unit_range

__all__ = ["MODES", "Mode", "crop_box", "preprocess", "resize_frame", "target_size"]

PATCH = 16
Mode = Literal["balanced", "max_size"]
MODES: tuple[Mode, ...] = get_args(Mode)
_MIN_ASPECT, _MAX_ASPECT = 0.5, 2.0  # height / width


def crop_box(height: int, width: int) -> tuple[int, int, int, int]:
    """(top, left, height, width) of the part of a ``height``×``width`` frame that is resized: all of it, but for an
    aspect ratio (height / width) under 1:2 or over 2:1, centre-cropped to it (Python's ``round``, as upstream)."""
    aspect = height / width
    if aspect < _MIN_ASPECT:
        kept = round(height / _MIN_ASPECT)
        return 0, (width - kept) // 2, height, kept
    if aspect > _MAX_ASPECT:
        kept = round(width * _MAX_ASPECT)
        return (height - kept) // 2, 0, kept, width
    return 0, 0, height, width


def _patches(value: float) -> int:
    # numpy's rounding, halves to even, as Python's round on a float: at least one patch.
    return PATCH * max(1, round(value))


def target_size(height: int, width: int, resolution: int, mode: Mode) -> tuple[int, int]:
    """(height, width) a ``height``×``width`` frame is resized to at ``resolution`` (a multiple of 16)."""
    if mode not in MODES:
        raise TeacherError(f"VGGT-Omega preprocessing mode must be one of {', '.join(MODES)}, got {mode!r}")
    if resolution < PATCH or resolution % PATCH:
        raise TeacherError(f"VGGT-Omega resolution must be a positive multiple of {PATCH}, got {resolution}")
    _, _, height, width = crop_box(height, width)
    aspect = height / width
    if mode == "balanced":
        patches = (resolution / PATCH) ** 2
        cols = math.sqrt(patches / aspect)
        return _patches(patches / cols), _patches(cols)
    if aspect >= 1:
        return resolution, _patches(resolution / (PATCH * aspect))
    return _patches(resolution * aspect / PATCH), resolution


def resize_frame(frame: np.ndarray, resolution: int, mode: Mode) -> torch.Tensor:
    """``[H, W, 3]`` uint8 RGB → ``[3, H', W']`` uint8: the crop and resize, before the conversion to [0, 1]
    (kept uint8, a quarter of the bytes, until it reaches the teacher's device)."""
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"expected an [H, W, 3] uint8 RGB frame, got {frame.dtype} {list(frame.shape)}")
    new_height, new_width = target_size(*frame.shape[:2], resolution, mode)
    top, left, height, width = crop_box(*frame.shape[:2])
    image = Image.fromarray(np.ascontiguousarray(frame[top : top + height, left : left + width]))
    image = image.resize((new_width, new_height), Image.Resampling.BICUBIC)
    return torch.from_numpy(np.asarray(image).copy()).permute(2, 0, 1)


def preprocess(frame: np.ndarray, resolution: int, mode: Mode) -> torch.Tensor:
    """``[H, W, 3]`` uint8 RGB → ``[3, H', W']`` float32 in [0, 1], as ``load_and_preprocess_images`` gives one
    image (``mode`` and ``resolution`` its ``mode`` and ``image_resolution``)."""
    return to_unit_range(resize_frame(frame, resolution, mode))
