"""The student VLA (UniVLA) and the GLaD objective."""

from glad_train.model.losses import AlignmentHead, GladModel, GladOutput, distill_loss
from glad_train.model.student import TINY_TEXT, TINY_TOWERS, make_student, tiny_config
from glad_train.model.univla import (
    IGNORE_INDEX,
    IMAGE_SIZE,
    IMAGE_START,
    PATCH_GRID,
    UniVLA,
    UniVLAOutput,
    build_univla,
    load_univla,
    pixel_values,
    resize_frame,
    save_univla,
)

__all__ = [
    "IGNORE_INDEX",
    "IMAGE_SIZE",
    "IMAGE_START",
    "PATCH_GRID",
    "TINY_TEXT",
    "TINY_TOWERS",
    "AlignmentHead",
    "GladModel",
    "GladOutput",
    "UniVLA",
    "UniVLAOutput",
    "build_univla",
    "distill_loss",
    "load_univla",
    "make_student",
    "pixel_values",
    "resize_frame",
    "save_univla",
    "tiny_config",
]
