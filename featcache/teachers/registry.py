"""Resolving a teacher: its options checked and its weights pinned by checksum, once, before any work is planned, into
the picklable spec from which each worker builds its own teacher; and the spec a store's provenance names.

Every kind of teacher (featcache.teachers.kinds) is resolved the same way, asking its record; the runner sees one
interface (``featcache.teachers.base.TeacherRecipe``): the rows' shape and dtype, which frames a row needs
(``decode``), and the rows of them (``compute``).
"""

from __future__ import annotations

from dataclasses import fields, replace
from functools import lru_cache
from typing import Any

from featcache.errors import TeacherError, listed
from featcache.teachers.base import OPTION_FLAGS, TeacherKind, TeacherRecipe
from featcache.teachers.common.checkpoints import checkpoint_path, pinned_sha256
from featcache.teachers.kinds import register_teacher, teacher_kind, teacher_presets
from featcache.teachers.options import TeacherOptions

__all__ = ["build_teacher", "load_teacher", "register_teacher", "resolve_teacher", "spec_from_provenance"]

_DEFAULTS = {f.name: f.default for f in fields(TeacherOptions)}


def resolve_teacher(teacher: str | TeacherOptions | None = None, **fields: Any) -> TeacherRecipe:
    """Check the options and pin the weights by checksum, once, before any work is planned.

    ``teacher``: a preset name or ``TeacherOptions``; ``fields``: ``TeacherOptions`` fields to set, the others keep
    their defaults (``resolve_teacher("vggt-tiny", random_init=True, grid=(4, 4))``).
    """
    if isinstance(teacher, TeacherOptions):
        options = replace(teacher, **fields)
    else:
        options = TeacherOptions(**({"name": teacher} if teacher is not None else {}), **fields)
    kind = _kind_of(options)
    _refuse_foreign_options(kind, options)
    if options.config is not None:
        name, config = kind.custom, kind.config.from_json(options.config)
    elif options.name in kind.presets:
        name, config = options.name, kind.presets[options.name]
    else:
        raise TeacherError(f"--teacher {kind.custom} needs --teacher-config JSON ({kind.name} config fields)")
    spec = kind.spec.from_options(name, config, options)
    if _random_weights(options.random_init, options.weights, kind.weights_hint):
        return replace(spec, random_init_seed=options.seed)
    # The checkpoint is pinned by its file: a hub id's file is downloaded here, once, into the hub cache. Only what
    # tells whether it fits is read (a safetensors header) and its bytes hashed; the workers load that same cached
    # file, so they never ask the hub, and the spec's build checks they loaded what was hashed here.
    path = checkpoint_path(options.weights, kind.checkpoint_file)
    kind.check_weights(path, config)
    return replace(spec, weights=str(path), weights_sha256=pinned_sha256(path))


def _kind_of(options: TeacherOptions) -> TeacherKind:
    """The kind ``options.name`` belongs to; with a config file, a name of no kind is the default teacher's kind."""
    kind = teacher_kind(options.name)
    if kind is None and options.config is not None:
        kind = teacher_kind(_DEFAULTS["name"])
    if kind is None:
        raise TeacherError(f"unknown teacher {options.name!r}; known: {listed(teacher_presets())} (or --teacher-config "
                           "JSON)")  # fmt: skip
    return kind


def _refuse_foreign_options(kind: TeacherKind, options: TeacherOptions) -> None:
    """Refuse the options ``kind`` does not take, where given: set to neither their default nor the value the kind
    runs with."""
    given = [flag for field, flag in OPTION_FLAGS.items() if field not in kind.options
             and getattr(options, field) not in (_DEFAULTS[field], kind.fixed.get(field))]  # fmt: skip
    if given:
        raise TeacherError(kind.refusal.format(flags=", ".join(given), name=options.name))


def _random_weights(random_init: bool, weights: str | None, what: str) -> bool:
    """True for --random-init; refuses both or neither of it and --teacher-weights (``what``: the weights asked for)."""
    if random_init and weights is not None:
        raise TeacherError("--random-init and --teacher-weights exclude each other")
    if not random_init and weights is None:
        raise TeacherError(f"give --teacher-weights {what}, or --random-init")
    return random_init


def spec_from_provenance(data: dict[str, Any]) -> TeacherRecipe:
    """The spec an array's ``teacher`` provenance was made with, to recompute its rows."""
    kind = teacher_kind(data["name"])
    if kind is None:
        raise TeacherError(f"the store's teacher {data['name']!r} is of no kind this featcache knows")
    return kind.spec.from_provenance(data)


def build_teacher(spec: TeacherRecipe, device: str = "cpu") -> Any:
    """The teacher ``spec`` names, its weights checked to be the ones pinned."""
    return spec.build(device)


@lru_cache(maxsize=2)
def load_teacher(spec: TeacherRecipe, device: str):
    """One teacher per process and device: workers load it on their first task, never receive it."""
    return spec.build(device)
