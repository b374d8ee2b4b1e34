"""UniVLA's latent action model: labels frame pairs with the four codes that become UniVLA's ``<ACT_k>`` tokens."""

from featcache.teachers.lam.config import PRESETS, LAMConfig
from featcache.teachers.lam.model import FRAME_SIZE, NUM_CODES, LatentActionModel, LatentActions
from featcache.teachers.lam.weights import DROPPED_PREFIXES, load_lam, read_checkpoint

__all__ = [
    "DROPPED_PREFIXES",
    "FRAME_SIZE",
    "LAMConfig",
    "LatentActionModel",
    "LatentActions",
    "NUM_CODES",
    "PRESETS",
    "load_lam",
    "read_checkpoint",
]
