"""VGGT's teacher: the common pooled target over VGGT's aggregator, after VGGT's crop mode."""

from __future__ import annotations

from functools import partial

from featcache.teachers.common.pooled import PooledPatchTeacher, pool_patch_tokens, teacher_targets
from featcache.teachers.vggt.preprocess import resize_frames

__all__ = ["VGGTTeacher", "pool_patch_tokens", "teacher_targets"]

# VGGTTeacher(aggregator, TargetSpec(), device, precision=None, compile=False)
VGGTTeacher = partial(PooledPatchTeacher, resize_frames=resize_frames)
