"""VGGT as the teacher: the aggregator of facebookresearch/vggt, weights-compatible with ``facebook/VGGT-1B``."""

from featcache.teachers.vggt.aggregator import Aggregator
from featcache.teachers.vggt.config import PRESETS, PatchEmbedConfig, VGGTConfig
from featcache.teachers.vggt.memory import activation_bytes_per_frame, auto_batch_size
from featcache.teachers.vggt.preprocess import PREPROCESSING, crop_size, preprocess_frame, preprocess_frames
from featcache.teachers.vggt.teacher import (
    PRECISIONS,
    Precision,
    TargetSpec,
    VGGTTeacher,
    check_grid,
    default_precision,
    patch_grid,
    pool_patch_tokens,
    window_positions,
)
from featcache.teachers.vggt.weights import check_weights, file_sha256, load_aggregator, random_aggregator

__all__ = [
    "Aggregator",
    "PRECISIONS",
    "PRESETS",
    "PREPROCESSING",
    "PatchEmbedConfig",
    "Precision",
    "TargetSpec",
    "VGGTConfig",
    "VGGTTeacher",
    "activation_bytes_per_frame",
    "auto_batch_size",
    "check_grid",
    "check_weights",
    "crop_size",
    "default_precision",
    "file_sha256",
    "load_aggregator",
    "patch_grid",
    "pool_patch_tokens",
    "preprocess_frame",
    "preprocess_frames",
    "random_aggregator",
    "window_positions",
]
