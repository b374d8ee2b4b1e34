"""The student VLA (UniVLA) and the GLaD objective.

Each name is loaded from its submodule on first use: ``glad_train.model.preprocess`` (what the data layer uses)
imports neither timm nor transformers.
"""

from featcache import lazy_exports

_EXPORTS = {
    "IGNORE_INDEX": "univla",
    "IMAGE_SIZE": "univla",
    "IMAGE_START": "univla",
    "LLAMA2_7B_TEXT": "student",
    "PATCH_GRID": "univla",
    "TINY_TEXT": "student",
    "TINY_TOWERS": "student",
    "ActionDecoder": "action_decoder",
    "AlignmentHead": "losses",
    "GladModel": "losses",
    "GladOutput": "losses",
    "UniVLA": "univla",
    "UniVLAOutput": "univla",
    "apply_lora": "univla",
    "build_univla": "univla",
    "distill_loss": "losses",
    "load_action_decoder": "action_decoder",
    "load_univla": "univla",
    "lora_targets": "univla",
    "make_student": "student",
    "pixel_values": "preprocess",
    "rebuild_buffers": "univla",
    "resize_frame": "preprocess",
    "save_univla": "univla",
    "save_univla_state": "univla",
    "tiny_config": "student",
    "univla_config": "student",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
