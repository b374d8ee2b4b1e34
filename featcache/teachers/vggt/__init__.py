"""VGGT as the teacher: the aggregator of facebookresearch/vggt, weights-compatible with ``facebook/VGGT-1B``."""

from featcache.lazy import lazy_exports

# Each name from its submodule, on first use: the torch-free ones (configs) import no torch.
_EXPORTS = {
    "Aggregator": "aggregator",
    "PRESETS": "config",
    "PatchEmbedConfig": "config",
    "TargetSpec": "config",
    "VGGTConfig": "config",
    "activation_bytes_per_frame": "memory",
    "PREPROCESSING": "preprocess",
    "preprocess_frame": "preprocess",
    "preprocess_frames": "preprocess",
    "PRECISIONS": "config",
    "Precision": "config",
    "VGGTTeacher": "teacher",
    "check_grid": "frames",
    "frame_windows": "frames",
    "default_precision": "teacher",
    "patch_grid": "frames",
    "pool_patch_tokens": "teacher",
    "teacher_targets": "teacher",
    "window_positions": "frames",
    "check_weights": "fit",
    "load_aggregator": "weights",
    "random_aggregator": "weights",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
