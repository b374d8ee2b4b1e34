"""Reading a VGGT checkpoint, and whether it fits a config, told from its tensor names and shapes: for a
``.safetensors`` file from its header alone (no torch, no tensor data read), so a run refuses a wrong checkpoint in
well under a second."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from featcache.errors import TeacherError, WeightsMismatchError
from featcache.teachers.fit import refuse_misfit
from featcache.teachers.vggt.config import VGGTConfig

if TYPE_CHECKING:  # a .pt checkpoint is read with torch; a .safetensors header without it
    import torch

__all__ = ["PREFIX", "check_fits", "check_weights", "checkpoint_shapes", "read_state_dict"]

PREFIX = "aggregator."


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A ``.safetensors`` file or a pickled ``.pt``/``.pth`` state dict, on the CPU."""
    import torch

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


def checkpoint_shapes(path: str | Path) -> dict[str, tuple[int, ...]]:
    """Each tensor's name and shape: a safetensors header, or (``.pt``/``.pth``) the memory-mapped state dict."""
    path = Path(path)
    if path.suffix != ".safetensors":
        return {k: tuple(v.shape) for k, v in read_state_dict(path).items()}
    from safetensors import safe_open

    try:
        with safe_open(path, framework="numpy") as f:
            return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except Exception as err:  # safetensors reports a bad header in several ways
        raise TeacherError(f"cannot read teacher weights {path}: {err}") from err


def check_fits(shapes: Mapping[str, tuple[int, ...]], config: VGGTConfig, source: str) -> None:
    """Refuse, naming the tensors, a checkpoint (its name → shape) that does not fit ``config``; heads are ignored."""
    ours = {k: v for k, v in shapes.items() if k.startswith(PREFIX)}
    if not ours:
        raise WeightsMismatchError(f"{source} holds no '{PREFIX}*' keys: not a VGGT checkpoint")
    refuse_misfit(config.tensor_shapes(), ours, source, "teacher")


def check_weights(path: str | Path, config: VGGTConfig) -> None:
    """Refuse, before any work starts, a checkpoint that does not fit ``config``."""
    check_fits(checkpoint_shapes(path), config, str(path))
