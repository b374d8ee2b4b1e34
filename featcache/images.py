"""Frame resizing shared by the latent action model's labels and the student's images: one filter, one place."""

from __future__ import annotations

import numpy as np
from PIL import Image

__all__ = ["resize_lanczos"]


def resize_lanczos(frame: np.ndarray, size: int) -> np.ndarray:
    """One ``[H, W, 3]`` uint8 frame to ``size``x``size`` with Pillow's LANCZOS (a=3, antialiased), aspect ratio
    ignored, as UniVLA's RLDS pipeline resizes (dlimp's ``resize_image``: TensorFlow's ``lanczos3`` with antialias,
    rounded to uint8). Pillow differs from TF's kernel by 1 level on 15-21 % of values, by more on under 0.05 %
    (``glad_train.model.univla.pixel_values`` gives the measurement)."""
    if frame.shape[:2] == (size, size):
        return frame
    return np.asarray(Image.fromarray(frame).resize((size, size), Image.Resampling.LANCZOS))
