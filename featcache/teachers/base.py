"""What the runner needs of a teacher."""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch

__all__ = ["Teacher"]


class Teacher(Protocol):
    @property
    def feature_dim(self) -> int: ...

    def prepare(self, windows: np.ndarray) -> torch.Tensor:
        """``[N, T, H, W, 3]`` uint8 RGB windows → the teacher's input, on the CPU: no device work."""
        ...

    def encode(self, prepared: torch.Tensor) -> torch.Tensor:
        """``prepare``'s output → ``[N, Np, D]`` float32 targets of each window's last frame (on the device)."""
        ...

    def targets(self, windows: np.ndarray) -> torch.Tensor:
        """``encode(prepare(windows))`` on the CPU."""
        ...
