"""Loading UniVLA's latent action model from its Lightning checkpoint (``lam-stage-2.ckpt``), safely and strictly."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch

from featcache.errors import TeacherError, WeightsMismatchError
from featcache.teachers.common.checkpoints import file_sha256
from featcache.teachers.common.fit import refuse_misfit
from featcache.teachers.common.frozen import frozen_from
from featcache.teachers.lam.config import HUB_CHECKPOINT_FILE, LAMConfig
from featcache.teachers.lam.model import LatentActionModel

__all__ = ["DROPPED_PREFIXES", "HUB_CHECKPOINT_FILE", "PREFIX", "check_lam_weights", "load_lam", "read_checkpoint"]

PREFIX = "lam."  # the Lightning module holds the model as ``self.lam``
# Checkpoint tensors that labelling does not use: accepted whatever their shapes, and dropped.
DROPPED_PREFIXES: tuple[str, ...] = (
    "lam.decoder.",  # reconstructs the next frame's DINOv2 features: a training target only
    "lam.patch_up.",  # the decoder's input projections
    "lam.action_up.",
    "lam.action_up_uncontrol.",
    "lam.to_codebook_uncontrol.",  # the task-irrelevant latents' projection and codebook: not the latent action
    "lam.vq.",
)


def read_checkpoint(path: str | Path) -> dict[str, torch.Tensor]:
    """The ``state_dict`` of a Lightning checkpoint, unpickled with ``weights_only=True`` (no code runs)."""
    path = Path(path)
    if not path.is_file():
        raise TeacherError(f"LAM checkpoint not found: {path}")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as err:  # torch reports unsafe or corrupt files in several ways
        raise TeacherError(
            f"cannot read LAM checkpoint {path} with weights_only=True: {err}. A checkpoint that also pickles other"
            " objects can be read by allowing those classes with torch.serialization.safe_globals, or by saving"
            " {'state_dict': ...} alone from a trusted copy"
        ) from err
    state = checkpoint.get("state_dict") if isinstance(checkpoint, Mapping) else None
    if not isinstance(state, Mapping):
        raise WeightsMismatchError(f"{path} holds no 'state_dict': not a Lightning checkpoint")
    return dict(state)


def _check_fits(model: LatentActionModel, state: Mapping[str, torch.Tensor], source: str) -> dict[str, torch.Tensor]:
    """The tensors ``model`` needs, unprefixed; anything missing, mis-shaped or unknown is refused, by name."""
    kept = {k: v for k, v in state.items() if not k.startswith(DROPPED_PREFIXES)}
    expected = {PREFIX + k: tuple(v.shape) for k, v in model.state_dict().items()}
    refuse_misfit(expected, kept, source, "LAM")
    return {k[len(PREFIX) :]: v for k, v in kept.items()}


def check_lam_weights(path: str | Path, config: LAMConfig) -> None:
    """Refuse, by tensor name, a checkpoint that does not fit ``config``, before any work is planned (memory-mapped:
    nothing is loaded)."""
    with torch.device("meta"):
        model = LatentActionModel(config)
    _check_fits(model, read_checkpoint(path), str(path))


def load_lam(checkpoint: str | Path | Mapping[str, torch.Tensor], config: LAMConfig) -> LatentActionModel:
    """The latent action model of ``checkpoint``, in float32, eval mode and frozen.

    ``checkpoint``: a Lightning ``.ckpt`` file, or its ``state_dict`` (keys ``lam.…``). Every tensor the model
    needs must be there with its shape; the ones under ``DROPPED_PREFIXES`` are ignored; any other is refused.
    The returned module's ``weights_sha256`` records the checksum of the file (``None`` for a state dict).
    """
    if isinstance(checkpoint, Mapping):
        state, source, sha256 = checkpoint, "the state dict", None
    else:
        state, source, sha256 = read_checkpoint(checkpoint), str(checkpoint), file_sha256(checkpoint)
    with torch.device("meta"):
        model = LatentActionModel(config)
    tensors = _check_fits(model, state, source)
    return frozen_from(lambda: LatentActionModel(config), {k: v.float() for k, v in tensors.items()}, sha256)
