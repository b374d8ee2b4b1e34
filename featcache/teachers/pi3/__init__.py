"""Pi3 (yyfz/Pi3), the geometry teacher of GLaD's encoder ablation: its trunk, weights and preprocessing."""

from featcache.lazy import lazy_exports

# Each name from its submodule, on first use: the torch-free ones (configs) import no torch.
_EXPORTS = {
    "PRESETS": "config",
    "Pi3Config": "config",
    "Pi3Trunk": "model",
    "check_pi3_weights": "weights",
    "load_pi3": "weights",
    "random_pi3": "weights",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
