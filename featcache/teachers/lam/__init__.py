"""UniVLA's latent action model: labels frame pairs with the four codes that become UniVLA's ``<ACT_k>`` tokens."""

from featcache.teachers.lam.config import PRESETS, LAMConfig
from featcache.teachers.lam.model import FRAME_SIZE, NUM_CODES, LatentActionModel, LatentActions, random_lam
from featcache.teachers.lam.weights import (
    DROPPED_PREFIXES,
    HUB_CHECKPOINT_FILE,
    check_lam_weights,
    load_lam,
    read_checkpoint,
)

__all__ = [
    "DROPPED_PREFIXES",
    "FRAME_SIZE",
    "HUB_CHECKPOINT_FILE",
    "LAMConfig",
    "LatentActionModel",
    "LatentActions",
    "NUM_CODES",
    "PRESETS",
    "check_lam_weights",
    "load_lam",
    "random_lam",
    "read_checkpoint",
]
