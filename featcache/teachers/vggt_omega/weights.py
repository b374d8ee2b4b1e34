"""Loading VGGT-Ω's trunk from a released checkpoint (``vggt_omega_1b_512.pt``, ``vggt_omega_1b_256_text.pt``:
pickled state dicts of the whole ``VGGTOmega``) or a safetensors file: strict on every ``aggregator.*`` tensor,
buffers included (the ``bias_mask`` of every qkv projection and the two RoPE ``periods`` are taken from the file);
the camera, dense and text-alignment heads are ignored by name."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from featcache.errors import WeightsMismatchError
from featcache.teachers.common.checkpoints import checkpoint_shapes, read_state_dict
from featcache.teachers.common.fit import refuse_misfit
from featcache.teachers.common.frozen import checkpoint_state, frozen_from, frozen_random
from featcache.teachers.vggt_omega.config import HEADS, PREFIX, VGGTOmegaConfig
from featcache.teachers.vggt_omega.model import VGGTOmegaAggregator

__all__ = ["check_vggt_omega_weights", "load_vggt_omega", "random_vggt_omega"]


def _config(config: VGGTOmegaConfig | dict[str, Any]) -> VGGTOmegaConfig:
    return config if isinstance(config, VGGTOmegaConfig) else VGGTOmegaConfig.from_dict(config)


def _check(shapes: Mapping[str, Any], config: VGGTOmegaConfig, source: str) -> None:
    """Refuse, naming the tensors, a checkpoint whose tensors other than the heads are not exactly the trunk's."""
    trunk = {k: v for k, v in shapes.items() if not k.startswith(HEADS)}
    if not any(k.startswith(PREFIX) for k in trunk):
        raise WeightsMismatchError(f"{source} holds no '{PREFIX}*' keys: not a VGGT-Omega checkpoint")
    refuse_misfit(config.tensor_shapes(), trunk, source, "VGGT-Omega")


def check_vggt_omega_weights(path: str | Path, config: VGGTOmegaConfig | dict[str, Any]) -> None:
    """Refuse, before any work starts, a checkpoint that does not fit ``config`` (a safetensors file from its
    header alone; a ``.pt`` memory-mapped, its tensors not read)."""
    _check(checkpoint_shapes(path), _config(config), str(path))


def load_vggt_omega(config: VGGTOmegaConfig | dict[str, Any],
                    weights_path: str | Path | Mapping[str, torch.Tensor]) -> VGGTOmegaAggregator:  # fmt: skip
    """The trunk, frozen in eval mode, in float32: ``config`` a ``VGGTOmegaConfig`` or its dict (a fixture's
    ``config``), ``weights_path`` a ``.pt``/``.pth`` (loaded with ``weights_only=True``) or ``.safetensors`` file,
    or a state dict. ``weights_sha256`` records the bytes loaded (``None`` for a state dict)."""
    config = _config(config)
    state, source, sha256 = checkpoint_state(weights_path, read_state_dict)
    _check(state, config, source)
    tensors = {k[len(PREFIX) :]: v.float() for k, v in state.items() if k.startswith(PREFIX)}
    return frozen_from(lambda: VGGTOmegaAggregator(config), tensors, sha256)


def random_vggt_omega(config: VGGTOmegaConfig | dict[str, Any], seed: int = 0) -> VGGTOmegaAggregator:
    """A random-weight trunk (demos, tests and benchmarks only: its features mean nothing)."""
    config = _config(config)
    return frozen_random(lambda: VGGTOmegaAggregator(config), seed)
