"""Pi3 as a teacher: VGGT's target (the last frame of a window, one decoder pair's patch tokens pooled to the
student's grid) from Pi3's trunk, after Pi3's own preprocessing."""

from __future__ import annotations

from featcache.teachers.pi3.preprocess import PREPROCESSING, resize_frames
from featcache.teachers.vggt.teacher import VGGTTeacher

__all__ = ["Pi3Teacher"]


class Pi3Teacher(VGGTTeacher):
    preprocessing = PREPROCESSING
    resize_frames = staticmethod(resize_frames)
