"""The kinds of teacher: one ``TeacherKind`` record each (featcache.teachers.base), declared by its package and
registered here. Every rule about a teacher asks its kind: resolving one (featcache.teachers.registry), the options
it takes and their help (featcache.teachers.options). Torch-free.

A new kind is its package (a spec: a ``PooledPatchSpec`` of featcache.teachers.common for a pooled geometry target)
plus one ``register_teacher`` call; a kind that fills a new array also registers it (featcache.arrays), and one
whose preprocessing shows the student another region of the frame declares it (featcache.crop).
"""

from __future__ import annotations

from featcache.teachers.base import TeacherKind
from featcache.teachers.lam.spec import LAM
from featcache.teachers.pi3.spec import PI3
from featcache.teachers.vggt.spec import VGGT

__all__ = ["TEACHER_KINDS", "register_teacher", "teacher_kind", "teacher_presets"]

TEACHER_KINDS: dict[str, TeacherKind] = {}


def register_teacher(kind: TeacherKind) -> TeacherKind:
    """Add ``kind``; its presets and custom name must be its own."""
    if kind.name in TEACHER_KINDS:
        raise ValueError(f"teacher kind {kind.name!r} is already registered")
    taken = sorted(name for name in [*kind.presets, kind.custom] if teacher_kind(name) is not None)
    if taken:
        raise ValueError(f"teacher names {', '.join(taken)} already belong to another kind")
    TEACHER_KINDS[kind.name] = kind
    return kind


def teacher_kind(name: str) -> TeacherKind | None:
    """The kind a teacher name (a preset, or a kind's custom name) belongs to; ``None`` for a name of none."""
    return next((kind for kind in TEACHER_KINDS.values() if kind.owns(name)), None)


def teacher_presets() -> list[str]:
    """Every kind's presets, in registration order."""
    return [name for kind in TEACHER_KINDS.values() for name in kind.presets]


register_teacher(VGGT)
register_teacher(PI3)
register_teacher(LAM)
