"""The optimiser presets (``--optim-preset``) and the image augmentation each student preset trains with."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from glad_train.errors import ConfigError

__all__ = ["IMAGE_AUG_DEFAULT", "OPTIM_PRESETS", "OptimName", "OptimPreset", "Schedule", "optim_preset"]

OptimName = Literal["default", "paper", "univla-libero", "glad-libero"]
Schedule = Literal["cosine", "constant", "step"]

# --image-aug's default by --preset: UniVLA trains the 7B with its augmentation; the toy student trains without.
IMAGE_AUG_DEFAULT: dict[str, str] = {"tiny": "none", "univla-7b": "univla"}


@dataclass(frozen=True)
class OptimPreset:
    """AdamW and its learning-rate schedule."""

    lr: float
    weight_decay: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 0
    schedule: Schedule = "cosine"
    min_lr_ratio: float = 0.1
    clip_grad: float = 1.0


# ("default" | "paper", model preset) → optimiser. "paper" is GLaD's pretraining learning rate; the rest of it
# (constant schedule, no weight decay, clip 1.0) follows OpenVLA/Prismatic's VLA training recipe.
OPTIM_PRESETS: dict[tuple[str, str], OptimPreset] = {
    ("default", "tiny"): OptimPreset(lr=1e-3, weight_decay=0.01, warmup_steps=5, schedule="cosine"),
    ("default", "univla-7b"): OptimPreset(lr=2e-5, warmup_steps=500, schedule="cosine"),
    ("paper", "tiny"): OptimPreset(lr=5e-7, warmup_steps=0, schedule="constant"),
    ("paper", "univla-7b"): OptimPreset(lr=5e-7, warmup_steps=0, schedule="constant"),
}
# Post-training on LIBERO: UniVLA's finetune_libero.py (AdamW 3.5e-4, weight decay 1e-3, x0.1 at 80 % of the
# steps), and the paper's learning rate for GLaD's second stage (3.5e-5), otherwise the same.
for _preset in ("tiny", "univla-7b"):
    OPTIM_PRESETS[("univla-libero", _preset)] = OptimPreset(lr=3.5e-4, weight_decay=1e-3, schedule="step")
    OPTIM_PRESETS[("glad-libero", _preset)] = OptimPreset(lr=3.5e-5, weight_decay=1e-3, schedule="step")


def optim_preset(name: str, model_preset: str) -> OptimPreset:
    try:
        return OPTIM_PRESETS[(name, model_preset)]
    except KeyError:
        names = sorted({n for n, _ in OPTIM_PRESETS})
        raise ConfigError(f"unknown --optim-preset {name!r}; choose from {', '.join(names)}") from None
