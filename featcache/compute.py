"""Computing stored rows: a frame's window from its source, the teacher's targets for it, checked finite.

Shared by the extraction task and by ``featcache verify --recompute``, so a recomputation is the same computation.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from typing import TYPE_CHECKING

import numpy as np
import torch

from featcache.errors import NonFiniteTargetsError
from featcache.sources.base import FrameSource, segments

if TYPE_CHECKING:
    from featcache.teachers.base import Teacher

__all__ = ["frame_windows", "refuse_non_finite", "teacher_targets"]


def frame_windows(source: FrameSource, camera: str, start: int, stop: int, window: int) -> np.ndarray:
    """``[stop - start, window, H, W, 3]`` uint8: frames ``[start, stop)`` each with those before it in its episode."""
    from featcache.teachers.vggt import window_positions

    windows = []
    for segment in segments(source.info.episodes, start, stop):
        first_needed = max(segment.first - window + 1, 0)
        frames = source.frames(camera, segment.episode, first_needed, segment.stop)
        positions = window_positions(range(segment.first, segment.stop), window)
        windows.append(frames[positions - first_needed])
    return np.concatenate(windows)


def teacher_targets(
    teacher: Teacher,
    windows: np.ndarray,
    batch_size: int,
    frames: np.ndarray,
    camera: str,
    device_lock: AbstractContextManager = nullcontext(),
) -> np.ndarray:
    """Targets ``[N, Np, D]`` in float16, computed ``batch_size`` windows at a time and checked finite. ``frames``:
    the global frame index of each window, for the error that names the frames at fault.

    Only ``encode`` runs under ``device_lock``: other threads of the worker prepare their batches, convert and write
    their shards meanwhile, so the device is kept busy (docs/distributed.md).
    """
    computed, finite = [], []
    for i in range(0, len(windows), batch_size):
        prepared = teacher.prepare(windows[i : i + batch_size])
        with device_lock:
            encoded = teacher.encode(prepared)
        # Cast and checked on the device: half the bytes to copy back; values beyond float16's range become inf
        # here (rounding as numpy's cast does), and are caught below.
        half = encoded.to(torch.float16)
        finite.append(torch.isfinite(half).flatten(1).all(1).cpu().numpy())
        computed.append(half.cpu().numpy())
    refuse_non_finite(finite, frames, f"teacher output for camera {camera} is not finite (NaN/Inf, or beyond float16's "
                      "range)")  # fmt: skip
    return np.concatenate(computed)


def refuse_non_finite(finite: list[np.ndarray], frames: np.ndarray, what: str) -> None:
    """Raise ``NonFiniteTargetsError`` naming the frames (``frames``: each row's global index) whose flag in the
    concatenated ``finite`` is False: a shard with any such row stores nothing."""
    bad = ~np.concatenate(finite)
    if bad.any():
        rows = np.asarray(frames)[bad].tolist()
        raise NonFiniteTargetsError(f"{what} at frames {rows[:8]}{' …' if len(rows) > 8 else ''}; nothing of it was stored")
