"""Learning rate: linear warm-up, then cosine decay to ``min_lr_ratio`` of the peak, constant, or one step down to
``min_lr_ratio`` at 80 % of the steps (UniVLA's post-training: ``StepLR(int(0.8 * steps), gamma=0.1)``)."""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["LRSchedule", "STEP_AT"]

STEP_AT = 0.8


@dataclass(frozen=True)
class LRSchedule:
    total_steps: int
    warmup_steps: int = 0
    kind: str = "cosine"
    min_lr_ratio: float = 0.1

    def __call__(self, step: int) -> float:
        """The multiplier of the peak learning rate for optimizer step ``step`` (0-based)."""
        if step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        if self.kind == "constant":
            return 1.0
        if self.kind == "step":
            return 1.0 if step < int(STEP_AT * self.total_steps) else self.min_lr_ratio
        span = max(self.total_steps - self.warmup_steps, 1)
        progress = min((step - self.warmup_steps) / span, 1.0)
        return self.min_lr_ratio + (1.0 - self.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))
