"""The student VLA (UniVLA) and the GLaD objective."""

from glad_train.model.action_decoder import ActionDecoder, load_action_decoder
from glad_train.model.losses import AlignmentHead, GladModel, GladOutput, distill_loss
from glad_train.model.student import (
    LLAMA2_7B_TEXT,
    TINY_TEXT,
    TINY_TOWERS,
    make_student,
    tiny_config,
    univla_config,
)
from glad_train.model.univla import (
    IGNORE_INDEX,
    IMAGE_SIZE,
    IMAGE_START,
    PATCH_GRID,
    UniVLA,
    UniVLAOutput,
    apply_lora,
    build_univla,
    load_univla,
    lora_targets,
    pixel_values,
    rebuild_buffers,
    resize_frame,
    save_univla,
    save_univla_state,
)

__all__ = [
    "IGNORE_INDEX",
    "IMAGE_SIZE",
    "IMAGE_START",
    "LLAMA2_7B_TEXT",
    "PATCH_GRID",
    "TINY_TEXT",
    "TINY_TOWERS",
    "ActionDecoder",
    "AlignmentHead",
    "GladModel",
    "GladOutput",
    "UniVLA",
    "UniVLAOutput",
    "apply_lora",
    "build_univla",
    "distill_loss",
    "load_action_decoder",
    "load_univla",
    "lora_targets",
    "make_student",
    "pixel_values",
    "rebuild_buffers",
    "resize_frame",
    "save_univla",
    "save_univla_state",
    "tiny_config",
    "univla_config",
]
