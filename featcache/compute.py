"""Computing stored rows: a frame's window from its source, the teacher's targets for it, checked finite.

Shared by the extraction task and by ``featcache verify --recompute``, so a recomputation is the same computation.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from featcache.errors import NonFiniteTargetsError
from featcache.sources.base import FrameSource, segments

if TYPE_CHECKING:
    from featcache.teachers.base import Teacher

__all__ = ["frame_windows", "teacher_targets"]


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


def teacher_targets(teacher: Teacher, windows: np.ndarray, batch_size: int, frames: np.ndarray, camera: str) -> np.ndarray:
    """Targets ``[N, Np, D]`` in float16, computed ``batch_size`` windows at a time and checked finite. ``frames``:
    the global frame index of each window, for the error that names the frames at fault."""
    computed = [teacher.targets(windows[i : i + batch_size]).numpy() for i in range(0, len(windows), batch_size)]
    with np.errstate(over="ignore"):  # overflow becomes inf, caught just below
        features = np.concatenate(computed).astype(np.float16)
    bad = ~np.isfinite(features).all(axis=(1, 2))
    if bad.any():
        rows = np.asarray(frames)[bad].tolist()
        raise NonFiniteTargetsError(
            f"teacher output for camera {camera} is not finite (NaN/Inf, or beyond float16's range) "
            f"at frames {rows[:8]}{' …' if len(rows) > 8 else ''}; nothing of it was stored"
        )
    return features
