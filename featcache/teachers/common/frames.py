"""Which frames a pooled target sees (a window ending at each frame), and the grid it may be pooled to: torch-free,
so options and teachers are checked before torch is imported."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from featcache.errors import TeacherError

if TYPE_CHECKING:  # the sources are imported where frames are decoded: resolving a teacher (the CLI) needs none
    from featcache.sources.base import FrameSource

__all__ = ["check_grid", "frame_windows", "window_positions"]


def window_positions(positions: Sequence[int], window: int) -> np.ndarray:
    """For frames at ``positions`` within their episode: ``[N, window]`` positions ending at each one.

    Before the episode's start the first frame repeats.
    """
    offsets = np.arange(-window + 1, 1)
    return np.maximum(np.asarray(positions, dtype=np.int64)[:, None] + offsets[None, :], 0)


def frame_windows(source: FrameSource, camera: str, start: int, stop: int, window: int) -> np.ndarray:
    """``[stop - start, window, H, W, 3]`` uint8: frames ``[start, stop)`` each with those before it in its episode."""
    from featcache.sources.base import segments

    windows = []
    for segment in segments(source.info.episodes, start, stop):
        first_needed = max(segment.first - window + 1, 0)
        frames = source.frames(camera, segment.episode, first_needed, segment.stop)
        positions = window_positions(range(segment.first, segment.stop), window)
        windows.append(frames[positions - first_needed])
    return np.concatenate(windows)


def check_grid(grid: tuple[int, int], patches: tuple[int, int]) -> None:
    """Refuse pooling ``grid`` from a smaller ``patches`` grid: adaptive pooling would repeat tokens, not add any."""
    if grid[0] > patches[0] or grid[1] > patches[1]:
        raise TeacherError(f"--grid {grid[0]}x{grid[1]} is larger than the teacher's patch grid "
                           f"{patches[0]}x{patches[1]}; use at most {patches[0]}x{patches[1]}")
