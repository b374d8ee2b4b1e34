"""The latent action model's configuration: the constructor arguments of UniVLA's LAM, plus its DINOv2's depth."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from featcache.errors import TeacherError
from featcache.teachers.base import read_config_json

__all__ = ["FRAME_SIZE", "HUB_CHECKPOINT_FILE", "LAMConfig", "NUM_CODES", "PRESETS"]

NUM_CODES = 4  # latent-action codes per frame pair (UniVLA's ``num_codes``)
FRAME_SIZE = 224  # UniVLA feeds the model 224x224 frames
HUB_CHECKPOINT_FILE = "lam-stage-2.ckpt"  # qwbu/univla-latent-action-model


@dataclass(frozen=True)
class LAMConfig:
    """``ControllableDINOLatentActionModel``'s arguments; the defaults are the released ``lam-stage-2.ckpt``'s.

    ``in_dim`` and ``patch_size`` are recorded as UniVLA's config gives them, but its DINOv2 ViT-B/14 is fixed: only
    3 and 14 fit it. ``dec_blocks`` sizes the decoder, which labelling does not run (its tensors are dropped on
    loading). ``num_latents`` is the size of the task-centric codebook whose indices are the latent actions.
    ``dino_depth`` is not UniVLA's: the real model has all 12 DINOv2 blocks; small reference models have fewer.
    """

    in_dim: int = 3
    model_dim: int = 768
    latent_dim: int = 128
    num_latents: int = 16
    patch_size: int = 14
    enc_blocks: int = 12
    dec_blocks: int = 12
    num_heads: int = 12
    dino_depth: int = 12

    def __post_init__(self) -> None:
        values = asdict(self)
        not_positive = [f"{name} ({value!r})" for name, value in values.items() if type(value) is not int or value <= 0]
        if not_positive:
            raise TeacherError("invalid LAM config: not a positive integer: " + ", ".join(not_positive))
        problems: list[str] = []
        if self.in_dim != 3:
            problems.append(f"in_dim must be 3 (RGB into DINOv2), got {self.in_dim}")
        if self.patch_size != 14:
            problems.append(f"patch_size must be 14 (DINOv2 ViT-B/14), got {self.patch_size}")
        if self.model_dim % self.num_heads:
            problems.append(f"model_dim ({self.model_dim}) must be a multiple of num_heads ({self.num_heads})")
        if problems:
            raise TeacherError("invalid LAM config: " + "; ".join(problems))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, path: str | Path) -> LAMConfig:
        """Read a config file (``featcache.teachers.base.read_config_json``)."""
        return cls.from_dict(read_config_json(path))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LAMConfig:
        """Fields left out keep the released model's values; unknown ones are refused, naming the known ones."""
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise TeacherError(f"unknown LAM config field(s): {', '.join(unknown)} (known: {', '.join(known)})")
        return cls(**data)


PRESETS: dict[str, LAMConfig] = {
    # UniVLA's released task-centric latent action model (qwbu/univla-latent-action-model, lam-stage-2.ckpt).
    "univla-lam": LAMConfig(),
    # The reference's small shape (lam_tiny_ref_a): demos and tests, with --random-init.
    "univla-lam-tiny": LAMConfig(model_dim=64, latent_dim=16, enc_blocks=2, dec_blocks=1, num_heads=4, dino_depth=1),
}
