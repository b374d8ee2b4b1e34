"""Loading the aggregator from a checkpoint in the published VGGT layout."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch

from featcache.teachers.common.checkpoints import read_state_dict
from featcache.teachers.common.frozen import checkpoint_state, frozen_from, frozen_random
from featcache.teachers.vggt.aggregator import Aggregator
from featcache.teachers.vggt.config import CHECKPOINT_KEYS, VGGTConfig

__all__ = ["load_aggregator", "random_aggregator"]


def load_aggregator(weights: str | Path | Mapping[str, torch.Tensor], config: VGGTConfig) -> Aggregator:
    """The aggregator of a VGGT checkpoint, in eval mode; head keys are ignored, aggregator keys loaded strictly.

    ``weights``: a local ``.safetensors``/``.pt`` file, a state dict, or a hub id such as ``facebook/VGGT-1B``.
    The returned module's ``weights_sha256`` records the checksum of the bytes loaded (``None`` for an in-memory
    state dict).
    """
    state, source, sha256 = checkpoint_state(weights, read_state_dict)
    CHECKPOINT_KEYS.check(state, config.tensor_shapes(), source)
    return frozen_from(lambda: Aggregator(config), CHECKPOINT_KEYS.tensors(state), sha256)


def random_aggregator(config: VGGTConfig, seed: int = 0) -> Aggregator:
    """A random-weight aggregator (demos and tests only: its features mean nothing)."""
    return frozen_random(lambda: Aggregator(config), seed)
