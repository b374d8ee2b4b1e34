"""Frames as both sides use them: RGB (``to_rgb``), and the resize shared by the latent action model's labels and
the student's images (``resize_lanczos``): one rule each, one place."""

from __future__ import annotations

import numpy as np
from PIL import Image

__all__ = ["resize_lanczos", "to_rgb"]


def to_rgb(frame: np.ndarray) -> np.ndarray:
    """An ``[H, W]``, ``[H, W, 1]`` (grayscale), ``[H, W, 3]`` or ``[H, W, 4]`` (RGBA) uint8 frame as ``[H, W, 3]``
    RGB: gray repeated on the three channels, alpha dropped (cv2's decoding of a PNG does the same)."""
    if frame.ndim == 2:
        frame = frame[:, :, None]
    if frame.ndim != 3 or frame.shape[2] not in (1, 3, 4):
        raise ValueError(f"expected an [H, W] or [H, W, 1|3|4] frame, got {list(frame.shape)}")
    if frame.shape[2] == 1:
        return np.repeat(frame, 3, axis=2)
    return np.ascontiguousarray(frame[:, :, :3])


def resize_lanczos(frame: np.ndarray, size: int) -> np.ndarray:
    """One ``[H, W, 3]`` uint8 frame to ``size``x``size`` with Pillow's LANCZOS (a=3, antialiased), aspect ratio
    ignored, as UniVLA's RLDS pipeline resizes (dlimp's ``resize_image``: TensorFlow's ``lanczos3`` with antialias,
    rounded to uint8). Pillow differs from TF's kernel by 1 level on 15-21 % of values, by more on under 0.05 %
    (``glad_train.model.univla.pixel_values`` gives the measurement)."""
    if frame.shape[:2] == (size, size):
        return frame
    return np.asarray(Image.fromarray(frame).resize((size, size), Image.Resampling.LANCZOS))
