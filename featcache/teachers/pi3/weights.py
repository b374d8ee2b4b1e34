"""Loading Pi3's trunk from the released checkpoint (``yyfz233/Pi3``, ``model.safetensors``): strict on the encoder,
the decoder and its register tokens; the point, confidence and camera heads and the normalisation buffers are
accepted and ignored by name."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch

from featcache.errors import WeightsMismatchError
from featcache.teachers.fit import refuse_misfit
from featcache.teachers.frozen import checkpoint_state, frozen_from, frozen_random
from featcache.teachers.pi3.config import Pi3Config
from featcache.teachers.pi3.model import Pi3Trunk
from featcache.teachers.vggt.fit import checkpoint_shapes, read_state_dict

__all__ = ["HEADS", "check_pi3_weights", "load_pi3", "random_pi3"]

# What the released checkpoint holds beyond the trunk: never needed for features.
HEADS = ("point_decoder.", "point_head.", "conf_decoder.", "conf_head.", "camera_decoder.", "camera_head.",
         "image_mean", "image_std")  # fmt: skip


def _trunk(shapes: Mapping[str, object]) -> dict[str, object]:
    return {k: v for k, v in shapes.items() if not k.startswith(HEADS)}


def _check(shapes: Mapping[str, object], config: Pi3Config, source: str) -> None:
    trunk = _trunk(shapes)
    if not any(k.startswith("decoder.") for k in trunk):
        raise WeightsMismatchError(f"{source} holds no 'decoder.*' keys: not a Pi3 checkpoint")
    refuse_misfit(config.tensor_shapes(), trunk, source, "Pi3")


def check_pi3_weights(path: str | Path, config: Pi3Config) -> None:
    """Refuse, before any work starts and from the header alone, a checkpoint that does not fit ``config``."""
    _check(checkpoint_shapes(path), config, str(path))


def load_pi3(weights: str | Path | Mapping[str, torch.Tensor], config: Pi3Config) -> Pi3Trunk:
    """Pi3's trunk, in eval mode, from a local file, a hub id (``yyfz233/Pi3``) or a state dict; ``weights_sha256``
    records the bytes loaded (``None`` for a state dict)."""
    state, source, sha256 = checkpoint_state(weights, read_state_dict)
    _check({k: tuple(v.shape) for k, v in state.items()}, config, source)
    tensors = {k: v.float() for k, v in _trunk(state).items()}
    # Upstream deletes the encoder's mask token (unused at inference); DINOv2's module keeps the parameter.
    tensors["encoder.mask_token"] = torch.zeros(1, config.encoder.embed_dim)
    return frozen_from(lambda: Pi3Trunk(config), tensors, sha256)


def random_pi3(config: Pi3Config, seed: int = 0) -> Pi3Trunk:
    """A random-weight trunk (demos and tests only)."""
    return frozen_random(lambda: Pi3Trunk(config), seed)
