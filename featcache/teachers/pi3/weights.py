"""Loading Pi3's trunk from the released checkpoint (``yyfz233/Pi3``, ``model.safetensors``): strict on the encoder,
the decoder and its register tokens; the point, confidence and camera heads and the normalisation buffers are
accepted and ignored by name."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch

from featcache.teachers.common.checkpoints import read_state_dict
from featcache.teachers.common.frozen import checkpoint_state, frozen_from, frozen_random
from featcache.teachers.pi3.config import CHECKPOINT_KEYS, HEADS, Pi3Config
from featcache.teachers.pi3.model import Pi3Trunk

__all__ = ["HEADS", "check_pi3_weights", "load_pi3", "random_pi3"]

check_pi3_weights = CHECKPOINT_KEYS.check_file


def load_pi3(weights: str | Path | Mapping[str, torch.Tensor], config: Pi3Config) -> Pi3Trunk:
    """Pi3's trunk, in eval mode, from a local file, a hub id (``yyfz233/Pi3``) or a state dict; ``weights_sha256``
    records the bytes loaded (``None`` for a state dict)."""
    state, source, sha256 = checkpoint_state(weights, read_state_dict)
    CHECKPOINT_KEYS.check(state, config.tensor_shapes(), source)
    tensors = CHECKPOINT_KEYS.tensors(state)
    # Upstream deletes the encoder's mask token (unused at inference); DINOv2's module keeps the parameter.
    tensors["encoder.mask_token"] = torch.zeros(1, config.encoder.embed_dim)
    return frozen_from(lambda: Pi3Trunk(config), tensors, sha256)


def random_pi3(config: Pi3Config, seed: int = 0) -> Pi3Trunk:
    """A random-weight trunk (demos and tests only)."""
    return frozen_random(lambda: Pi3Trunk(config), seed)
