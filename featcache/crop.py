"""Which part of a frame a teacher sees, by the preprocessing a store's provenance names: one declaration each
(``register_preprocessing``). Pure arithmetic, no torch.

Shared by the teachers, which record their preprocessing, and by the training side, which must show the student the
same region (and must not import the teachers).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

__all__ = [
    "CROP_518",
    "PATCH",
    "PREPROCESSINGS",
    "RESIZE_255000PX",
    "TARGET_WIDTH",
    "Preprocessing",
    "crop_size",
    "register_preprocessing",
    "resized_height",
    "seen_rows",
    "seen_rows_of",
    "whole_frame",
]

TARGET_WIDTH = 518
PATCH = 14


@dataclass(frozen=True)
class Preprocessing:
    """A teacher's preprocessing: ``id``, as a store's provenance records it, and ``seen_rows(height, width)``: the
    (first row, number of rows) of an original frame that it keeps (all columns always are)."""

    id: str
    seen_rows: Callable[[int, int], tuple[int, int]]


PREPROCESSINGS: dict[str, Preprocessing] = {}


def register_preprocessing(preprocessing: Preprocessing) -> Preprocessing:
    if preprocessing.id in PREPROCESSINGS:
        raise ValueError(f"preprocessing {preprocessing.id!r} is already registered")
    PREPROCESSINGS[preprocessing.id] = preprocessing
    return preprocessing


def seen_rows_of(preprocessing: str, height: int, width: int) -> tuple[int, int] | None:
    """``seen_rows`` for the teacher preprocessing a store names; ``None`` for one this featcache does not know."""
    known = PREPROCESSINGS.get(preprocessing)
    return None if known is None else known.seen_rows(height, width)


def whole_frame(height: int, width: int) -> tuple[int, int]:
    return 0, height


def resized_height(height: int, width: int) -> int:
    # Python's round() on purpose: the official code uses it, ties to even included.
    return round(height * (TARGET_WIDTH / width) / PATCH) * PATCH


def crop_size(height: int, width: int) -> tuple[int, int]:
    """(height, width) of a frame after VGGT's crop mode."""
    return min(resized_height(height, width), TARGET_WIDTH), TARGET_WIDTH


def seen_rows(height: int, width: int) -> tuple[int, int]:
    """(first row, number of rows) of the original frame that survive VGGT's centre crop."""
    resized = resized_height(height, width)
    if resized <= TARGET_WIDTH:
        return 0, height
    kept = round(height * TARGET_WIDTH / resized)
    return (height - kept) // 2, kept


# VGGT's crop mode (featcache.teachers.vggt.preprocess).
CROP_518 = register_preprocessing(Preprocessing(
    "vggt-crop-518: width to 518, height to round(H*518/W/14)*14 (Pillow bicubic), centre crop to 518", seen_rows
))  # fmt: skip
# Pi3's resize of the whole frame (featcache.teachers.pi3.preprocess): every row and column is seen.
RESIZE_255000PX = register_preprocessing(Preprocessing("pi3-lanczos-255000px/to-tensor", whole_frame))
