"""Pi3's teacher: the common pooled target (the last frame of a window, one decoder pair's patch tokens pooled to
the student's grid) over Pi3's trunk, after Pi3's own preprocessing."""

from __future__ import annotations

from functools import partial

from featcache.teachers.common.pooled import PooledPatchTeacher
from featcache.teachers.pi3.preprocess import resize_frames

__all__ = ["Pi3Teacher"]

# Pi3Teacher(trunk, TargetSpec(), device, precision=None, compile=False)
Pi3Teacher = partial(PooledPatchTeacher, resize_frames=resize_frames)
