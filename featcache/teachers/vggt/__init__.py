"""VGGT as the teacher: the aggregator of facebookresearch/vggt, weights-compatible with ``facebook/VGGT-1B``, and
its kind (``VGGT``: the pooled target of featcache.teachers.common after VGGT's crop mode)."""

from featcache.lazy import lazy_exports
from featcache.teachers.common.frames import check_grid, frame_windows, window_positions
from featcache.teachers.common.settings import PRECISIONS, Precision, TargetSpec, default_precision

# Each name from its submodule, on first use: the torch-free ones (configs, the kind) import no torch. The target's
# torch-free pieces are featcache.teachers.common's, named here too.
_EXPORTS = {
    "Aggregator": "aggregator",
    "PRESETS": "config",
    "PatchEmbedConfig": "config",
    "VGGTConfig": "config",
    "check_weights": "config",
    "patch_grid": "config",
    "activation_bytes_per_frame": "memory",
    "PREPROCESSING": "preprocess",
    "preprocess_frame": "preprocess",
    "preprocess_frames": "preprocess",
    "VGGT": "spec",
    "VGGTSpec": "spec",
    "VGGTTeacher": "teacher",
    "pool_patch_tokens": "teacher",
    "teacher_targets": "teacher",
    "load_aggregator": "weights",
    "random_aggregator": "weights",
}
_COMMON = ["PRECISIONS", "Precision", "TargetSpec", "check_grid", "default_precision", "frame_windows",
           "window_positions"]  # fmt: skip

__getattr__, _lazy = lazy_exports(__name__, _EXPORTS)
__all__ = sorted([*_lazy, *_COMMON])
