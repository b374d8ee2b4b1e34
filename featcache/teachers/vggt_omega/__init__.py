"""VGGT-Ω as a teacher: the trunk of facebookresearch/vggt-omega, weights-compatible with the released
``VGGT-Omega-1B-512`` and ``VGGT-Omega-1B-256-Text-Alignment`` checkpoints, and its own preprocessing."""

from featcache.lazy import lazy_exports

# Each name from its submodule, on first use: the config imports no torch.
_EXPORTS = {
    "DinoV3Config": "config",
    "VGGTOmegaConfig": "config",
    "VGGTOmegaAggregator": "model",
    "check_vggt_omega_weights": "weights",
    "load_vggt_omega": "weights",
    "random_vggt_omega": "weights",
    "preprocess": "preprocess",
    "target_size": "preprocess",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
