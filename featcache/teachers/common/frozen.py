"""A teacher's model, frozen: its tensors loaded strictly from a checkpoint, or random from a seed, and checked to
be the weights a run pinned. One way for every teacher's model."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import torch
from torch import nn

from featcache.errors import TeacherError
from featcache.teachers.common.checkpoints import checkpoint_path, file_sha256

__all__ = ["checkpoint_state", "frozen_from", "frozen_pinned", "frozen_random"]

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


def frozen_random(build: Callable[[], Model], seed: int,
                  redraw: Callable[[Model, torch.Generator], None] | None = None) -> Model:  # fmt: skip
    """``build()`` with random weights drawn from ``seed`` (demos and tests only: its outputs mean nothing), the
    caller's random state left as it was. ``redraw``: draws the model's weights again, its own way, from a generator
    seeded with ``seed`` (for a model whose constructor's initialisation does not suit it)."""
    state = torch.random.get_rng_state()
    try:
        torch.manual_seed(seed)
        model = build()
    finally:
        torch.random.set_rng_state(state)
    if redraw is not None:
        with torch.no_grad():
            redraw(model, torch.Generator().manual_seed(seed))
    return _frozen(model, None)


def frozen_pinned(spec: Any, random: Callable[..., Model], load: Callable[[Any, Any], Model]) -> Model:
    """The model a spec pins (``weights``, ``weights_sha256``, ``random_init_seed``, ``config``): ``random(config,
    seed=...)``, or ``load(weights, config)`` refused where its file's bytes are no longer the ones pinned."""
    if spec.random_init_seed is not None:
        return random(spec.config, seed=spec.random_init_seed)
    model = load(spec.weights, spec.config)
    if spec.weights_sha256 and model.weights_sha256 != spec.weights_sha256:
        raise TeacherError(f"teacher weights {spec.weights} changed since the run started (sha256 "
                           f"{model.weights_sha256}, expected {spec.weights_sha256})")  # fmt: skip
    return model
