"""Loading the aggregator from a checkpoint in the published VGGT layout."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from featcache.errors import TeacherError, WeightsMismatchError
from featcache.teachers.checkpoints import checkpoint_path, file_sha256
from featcache.teachers.fit import fit_problems
from featcache.teachers.vggt.aggregator import Aggregator
from featcache.teachers.vggt.config import VGGTConfig

__all__ = [
    "check_weights",
    "load_aggregator",
    "random_aggregator",
    "read_state_dict",
]

PREFIX = "aggregator."


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A ``.safetensors`` file or a pickled ``.pt``/``.pth`` state dict, on the CPU."""
    path = Path(path)
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            return load_file(path)
        state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as err:
        raise TeacherError(f"cannot read teacher weights {path}: {err}") from err
    if isinstance(state, Mapping) and isinstance(state.get("model"), Mapping):
        state = state["model"]
    if not isinstance(state, Mapping):
        raise TeacherError(f"teacher weights {path} do not hold a state dict")
    return dict(state)


def _check_fits(model: nn.Module, state: Mapping[str, torch.Tensor], source: str) -> dict[str, torch.Tensor]:
    ours = {k: v for k, v in state.items() if k.startswith(PREFIX)}
    if not ours:
        raise WeightsMismatchError(f"{source} holds no '{PREFIX}*' keys: not a VGGT checkpoint")
    expected = {PREFIX + k: tuple(v.shape) for k, v in model.state_dict().items()}
    problems = fit_problems(expected, ours)
    if problems:
        raise WeightsMismatchError(f"{source} does not fit the teacher config: " + "; ".join(problems))
    return {k[len(PREFIX) :]: v for k, v in ours.items()}


def _tensor_shapes(path: Path) -> dict[str, torch.Tensor]:
    """Keys and shapes of a checkpoint as meta tensors, without reading its data where the format allows."""
    if path.suffix == ".safetensors":
        from safetensors import safe_open

        try:
            with safe_open(path, framework="pt") as f:
                return {k: torch.empty(f.get_slice(k).get_shape(), device="meta") for k in f.keys()}
        except Exception as err:  # safetensors reports a bad header in several ways
            raise TeacherError(f"cannot read teacher weights {path}: {err}") from err
    return read_state_dict(path)


def check_weights(path: str | Path, config: VGGTConfig) -> None:
    """Refuse, before any work starts, a checkpoint that does not fit ``config``."""
    path = Path(path)
    with torch.device("meta"):
        model = Aggregator(config)
    _check_fits(model, _tensor_shapes(path), str(path))


def load_aggregator(weights: str | Path | Mapping[str, torch.Tensor], config: VGGTConfig) -> Aggregator:
    """The aggregator of a VGGT checkpoint, in eval mode; head keys are ignored, aggregator keys loaded strictly.

    ``weights``: a local ``.safetensors``/``.pt`` file, a state dict, or a hub id such as ``facebook/VGGT-1B``.
    The returned module's ``weights_sha256`` records the file's checksum (``None`` for an in-memory state dict).
    """
    sha256 = None
    if isinstance(weights, Mapping):
        state, source = weights, "the state dict"
    else:
        path = checkpoint_path(weights)
        state, source, sha256 = read_state_dict(path), str(path), file_sha256(path)
    with torch.device("meta"):
        model = Aggregator(config)
    tensors = _check_fits(model, state, source)
    model.load_state_dict({k: v.float() for k, v in tensors.items()}, strict=True, assign=True)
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
