"""What the runner needs of a teacher: its recipe (``TeacherRecipe``, picklable, sent with every task) and, for
VGGT, the loaded model's two steps (``Teacher``)."""

from __future__ import annotations

import json
from contextlib import AbstractContextManager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from featcache.errors import NonFiniteTargetsError, TeacherError

if TYPE_CHECKING:  # recipes are resolved and checked without torch
    import torch

__all__ = ["Teacher", "TeacherRecipe", "pinned_provenance", "read_config_json", "refuse_non_finite"]


def read_config_json(path: str | Path) -> dict[str, Any]:
    """A teacher config file's object; one that wraps it as ``{"config": {...}}`` (the reference files) works too."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise TeacherError(f"teacher config not found: {path}") from None
    except json.JSONDecodeError as err:
        raise TeacherError(f"teacher config {path} is not valid JSON: {err}") from None
    if isinstance(data, dict) and isinstance(data.get("config"), dict):
        data = data["config"]
    if not isinstance(data, dict):
        raise TeacherError(f"teacher config {path} must hold a JSON object")
    return data


def pinned_provenance(spec: Any) -> dict[str, Any]:
    """What pins any teacher's rows: its name, config and weights (by sha256, or a random-init seed)."""
    return {
        "name": spec.name,
        "config": spec.config.to_dict(),
        "weights": spec.weights,
        "weights_sha256": spec.weights_sha256,
        "random_init_seed": spec.random_init_seed,
        "real_teacher": spec.random_init_seed is None,
    }


class TeacherRecipe(Protocol):
    """A teacher pinned by its settings and weights (``TeacherSpec``: VGGT features; ``LAMSpec``: latent actions)."""

    array: str  # the store array it fills (a kind of featcache.arrays, which decides the rows' dtype)
    precision: str | None

    @property
    def row_shape(self) -> tuple[int, ...]: ...

    def for_device(self, device: str) -> TeacherRecipe:
        """This recipe with its device-dependent settings decided."""
        ...

    def provenance(self) -> dict[str, Any]: ...

    def check_frames(self, frame_shapes: dict[str, tuple[int, int]]) -> None:
        """Refuse, before any work, frames this teacher cannot make rows of."""
        ...

    def decode(self, source: Any, camera: str, start: int, stop: int) -> Any:
        """What rows ``[start, stop)`` (global frames) are computed from, decoded from ``source``."""
        ...

    def join(self, parts: list[Any]) -> Any:
        """``decode``'s outputs for several runs of frames, as one."""
        ...

    def build(self, device: str) -> Any:
        """The model, loaded on ``device``."""
        ...

    def compute(
        self, model: Any, inputs: Any, batch_size: int, frames: np.ndarray, camera: str, device_lock: AbstractContextManager
    ) -> np.ndarray:
        """Rows ``[N, *row_shape]`` of the array kind's dtype, checked valid; only device work runs under ``device_lock``."""
        ...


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

def refuse_non_finite(finite: list[np.ndarray], frames: np.ndarray, what: str) -> None:
    """Raise ``NonFiniteTargetsError`` naming the frames (``frames``: each row's global index) whose flag in the
    concatenated ``finite`` is False: a shard with any such row stores nothing."""
    bad = ~np.concatenate(finite)
    if bad.any():
        rows = np.asarray(frames)[bad].tolist()
        raise NonFiniteTargetsError(f"{what} at frames {rows[:8]}{' …' if len(rows) > 8 else ''}; nothing of it was stored")
