"""Which part of a frame a teacher sees: VGGT's crop mode, or Pi3's resize of the whole frame. Pure arithmetic, no
torch.

Shared by the teacher's preprocessing and by the training side, which must show the student the same region
(and must not import the teacher).
"""

from __future__ import annotations

__all__ = ["PI3_PREPROCESSING", "PREPROCESSING", "TARGET_WIDTH", "PATCH", "resized_height", "crop_size", "seen_rows",
           "seen_rows_of"]

TARGET_WIDTH = 518
PATCH = 14
PREPROCESSING = "vggt-crop-518: width to 518, height to round(H*518/W/14)*14 (Pillow bicubic), centre crop to 518"
# Pi3 resizes the whole frame (featcache.teachers.pi3.preprocess): every row and column is seen.
PI3_PREPROCESSING = "pi3-lanczos-255000px/to-tensor"


def resized_height(height: int, width: int) -> int:
    # Python's round() on purpose: the official code uses it, ties to even included.
    return round(height * (TARGET_WIDTH / width) / PATCH) * PATCH


def crop_size(height: int, width: int) -> tuple[int, int]:
    """(height, width) of a preprocessed ``height`` x ``width`` frame."""
    return min(resized_height(height, width), TARGET_WIDTH), TARGET_WIDTH


def seen_rows(height: int, width: int) -> tuple[int, int]:
    """(first row, number of rows) of the original frame that survive the centre crop; all columns always do."""
    resized = resized_height(height, width)
    if resized <= TARGET_WIDTH:
        return 0, height
    kept = round(height * TARGET_WIDTH / resized)
    return (height - kept) // 2, kept


def seen_rows_of(preprocessing: str, height: int, width: int) -> tuple[int, int] | None:
    """``seen_rows`` for the teacher preprocessing a store names; ``None`` for one this featcache does not know."""
    if preprocessing == PREPROCESSING:
        return seen_rows(height, width)
    if preprocessing == PI3_PREPROCESSING:
        return 0, height
    return None
