"""The student's view of a frame: the region the teacher saw, resized to UniVLA's 224x224.

The teacher's pooled grid cell (i, j) covers the same part of the image as the student's patch (i, j) only when both
see the same region: VGGT's crop mode centre-crops frames taller than they are wide, so the student crops them too;
Pi3 sees the whole frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from featcache import PREPROCESSINGS, listed, seen_rows_of
from glad_train.errors import DataMismatchError
from glad_train.model.preprocess import resize_frame

__all__ = ["Crop", "teacher_crop", "StudentView"]


@dataclass(frozen=True)
class Crop:
    top: int
    left: int
    height: int
    width: int


def teacher_crop(height: int, width: int, preprocessing: str) -> Crop:
    """The region of a ``height x width`` frame that the teacher's features describe."""
    seen = seen_rows_of(preprocessing, height, width)
    if seen is None:
        raise DataMismatchError(
            f"the store's teacher preprocessing is {preprocessing!r}; glad_train knows only "
            f"{listed(map(repr, PREPROCESSINGS))}, so it cannot tell which part of the frame the targets describe"
        )
    return Crop(seen[0], 0, seen[1], width)


@dataclass(frozen=True)
class StudentView:
    """Crop, then resize to 224x224 as UniVLA's frames are (``resize_frame``: no aspect-preserving padding, the
    patch grid must tile the teacher's grid)."""

    crop: Crop | None = None

    def __call__(self, image: np.ndarray) -> torch.Tensor:
        """``[H, W, 3]`` uint8 → ``[3, 224, 224]`` uint8."""
        if self.crop is not None:
            c = self.crop
            image = np.ascontiguousarray(image[c.top : c.top + c.height, c.left : c.left + c.width])
        return torch.from_numpy(np.ascontiguousarray(resize_frame(image).transpose(2, 0, 1)))
