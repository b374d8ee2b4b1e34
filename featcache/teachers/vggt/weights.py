"""Loading the aggregator from a checkpoint in the published VGGT layout."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch

from featcache.teachers.checkpoints import checkpoint_path, file_sha256
from featcache.teachers.vggt.aggregator import Aggregator
from featcache.teachers.vggt.config import VGGTConfig
from featcache.teachers.vggt.fit import PREFIX, check_fits, read_state_dict

__all__ = [
    "load_aggregator",
    "random_aggregator",
    "read_state_dict",
]


def load_aggregator(weights: str | Path | Mapping[str, torch.Tensor], config: VGGTConfig) -> Aggregator:
    """The aggregator of a VGGT checkpoint, in eval mode; head keys are ignored, aggregator keys loaded strictly.

    ``weights``: a local ``.safetensors``/``.pt`` file, a state dict, or a hub id such as ``facebook/VGGT-1B``.
    The returned module's ``weights_sha256`` records the checksum of the bytes loaded (``None`` for an in-memory
    state dict): hashed here, never taken from a memo, so a worker refuses a file changed since the run started.
    """
    sha256 = None
    if isinstance(weights, Mapping):
        state, source = weights, "the state dict"
    else:
        path = checkpoint_path(weights)
        state, source, sha256 = read_state_dict(path), str(path), file_sha256(path)
    check_fits({k: tuple(v.shape) for k, v in state.items()}, config, source)
    with torch.device("meta"):
        model = Aggregator(config)
    tensors = {k[len(PREFIX) :]: v.float() for k, v in state.items() if k.startswith(PREFIX)}
    model.load_state_dict(tensors, strict=True, assign=True)
    model.weights_sha256 = sha256
    return model.eval().requires_grad_(False)


def random_aggregator(config: VGGTConfig, seed: int = 0) -> Aggregator:
    """A random-weight aggregator (demos and tests only: its features mean nothing)."""
    generator_state = torch.random.get_rng_state()
    try:
        torch.manual_seed(seed)
        model = Aggregator(config)
    finally:
        torch.random.set_rng_state(generator_state)
    model.weights_sha256 = None
    return model.eval().requires_grad_(False)
