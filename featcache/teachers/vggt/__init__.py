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
    "auto_batch_size": "memory",
    "PREPROCESSING": "preprocess",
    "crop_size": "preprocess",
    "preprocess_frame": "preprocess",
    "preprocess_frames": "preprocess",
    "PRECISIONS": "teacher",
    "Precision": "teacher",
    "VGGTTeacher": "teacher",
    "check_grid": "teacher",
    "default_precision": "teacher",
    "patch_grid": "teacher",
    "pool_patch_tokens": "teacher",
    "window_positions": "teacher",
    "check_weights": "weights",
    "file_sha256": "weights",
    "load_aggregator": "weights",
    "random_aggregator": "weights",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
