"""UniVLA's latent action model: labels frame pairs with the four codes that become UniVLA's ``<ACT_k>`` tokens."""

from featcache.lazy import lazy_exports

# Each name from its submodule, on first use: the torch-free ones (configs) import no torch.
_EXPORTS = {
    "LAMConfig": "config",
    "PRESETS": "config",
    "FRAME_SIZE": "config",
    "NUM_CODES": "config",
    "LatentActionModel": "model",
    "LatentActions": "model",
    "random_lam": "model",
    "DROPPED_PREFIXES": "weights",
    "HUB_CHECKPOINT_FILE": "config",
    "check_lam_weights": "weights",
    "load_lam": "weights",
    "read_checkpoint": "weights",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
