"""A teacher's model, frozen: its tensors loaded strictly from a checkpoint, or random from a seed. One way for
every teacher's trunk (VGGT's aggregator, Pi3's trunk)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TypeVar

import torch
from torch import nn

from featcache.teachers.checkpoints import checkpoint_path, file_sha256

__all__ = ["checkpoint_state", "frozen_from", "frozen_random"]

Model = TypeVar("Model", bound=nn.Module)


def checkpoint_state(weights: str | Path | Mapping[str, torch.Tensor], read: Callable[[Path], Mapping]
                     ) -> tuple[Mapping[str, torch.Tensor], str, str | None]:  # fmt: skip
    """(tensors, what to call them in messages, the sha256 of their file) of ``weights``: a state dict (no sha256),
    a local file or a hub id's cached file, read with ``read``. The file is hashed here, never taken from a memo, so
    a worker refuses a file changed since the run started."""
    if isinstance(weights, Mapping):
        return weights, "the state dict", None
    path = checkpoint_path(weights)
    return read(path), str(path), file_sha256(path)


def _frozen(model: Model, sha256: str | None) -> Model:
    model.weights_sha256 = sha256
    return model.eval().requires_grad_(False)


def frozen_from(build: Callable[[], Model], tensors: Mapping[str, torch.Tensor], sha256: str | None) -> Model:
    """``build()`` on the meta device, given ``tensors`` (every one it has, strictly), in eval mode; its
    ``weights_sha256`` records the file they came from."""
    with torch.device("meta"):
        model = build()
    model.load_state_dict(tensors, strict=True, assign=True)
    return _frozen(model, sha256)


def frozen_random(build: Callable[[], Model], seed: int) -> Model:
    """``build()`` with random weights drawn from ``seed`` (demos and tests only: its outputs mean nothing), the
    caller's random state left as it was."""
    state = torch.random.get_rng_state()
    try:
        torch.manual_seed(seed)
        model = build()
    finally:
        torch.random.set_rng_state(state)
    return _frozen(model, None)
