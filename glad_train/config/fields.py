"""A configuration field declares, with its default, everything the rest of glad_train asks of it: its command-line
option (``flag``, ``help``, further ``click.option`` keywords; ``featcache.click_options`` builds it), the range it
is checked against (``minimum``), whether a resumed run may change it (``resume``), and the value a checkpoint
written before the field existed trained with (``before``)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import MISSING, field, fields
from typing import Any, Literal

from featcache import choices_of, type_hints
from glad_train.errors import ConfigError

__all__ = ["ResumeRule", "backfilled", "check_fields", "not_offered", "option", "resume_fields"]

# safe: a resumed run may change it; checked: it may change as long as what it stands for stays (the run checks
# that itself); absent: it must be the checkpoint's.
ResumeRule = Literal["safe", "checked"]


def option(default: Any, help: str, flag: str, *, choices: Sequence[str] | None = None, minimum: float | None = None,
           resume: ResumeRule | None = None, before: Any = MISSING, **click_kwargs: Any) -> Any:
    """A field with its command-line option; ``default=MISSING`` makes the option required.

    ``choices``: the values it may take, where its annotation is no ``Literal`` of them (they come from a registry).
    ``before``: what a checkpoint that predates the field (or holds ``None`` for it) trained with, a value or a
    function of that checkpoint's config dict.
    """
    metadata = {"flag": flag, "help": help, "click": click_kwargs, "minimum": minimum, "resume": resume,
                "before": before} | ({} if choices is None else {"choices": tuple(choices)})  # fmt: skip
    return field(metadata=metadata) if default is MISSING else field(default=default, metadata=metadata)


def not_offered(cls: type, name: str) -> Any:
    """Field ``name`` of ``cls`` as it is, its option hidden from a subclass's ``--help``: a subclass that cannot
    honour it lists only what it accepts, and still refuses the option, given, with its reason."""
    inherited = next(f for f in fields(cls) if f.name == name)
    metadata = dict(inherited.metadata) | {"click": inherited.metadata["click"] | {"hidden": True}}
    return field(default=inherited.default, metadata=metadata)


def check_fields(config: Any) -> None:
    """Refuse, by flag, a value outside its field's choices, a number that is not finite, one below its minimum."""
    hints = type_hints(type(config))
    for f in fields(config):
        choices = choices_of(f, hints[f.name])
        value = getattr(config, f.name)
        if choices and value is not None and value not in choices:
            raise ConfigError(f"{f.metadata['flag']} must be one of {', '.join(choices)}, got {value!r}")
    for f in fields(config):
        value = getattr(config, f.name)
        # NaN passes every comparison below: refuse it (and Inf) for every number, by its flag.
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{f.metadata.get('flag', f.name)} must be a finite number, got {value}")
    for f in fields(config):
        minimum, value = f.metadata.get("minimum"), getattr(config, f.name)
        if minimum is not None and value is not None and value < minimum:
            raise ConfigError(f"{f.metadata['flag']} must be >= {minimum}, got {value}")


def resume_fields(cls: type, rule: ResumeRule) -> frozenset[str]:
    """The fields of ``cls`` a resumed run may change under ``rule``."""
    return frozenset(f.name for f in fields(cls) if f.metadata.get("resume") == rule)


def backfilled(cls: type, saved: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's config dict with the value each field of ``cls`` it predates trained with."""
    filled = dict(saved)
    for f in fields(cls):
        before: Callable[[dict[str, Any]], Any] | Any = f.metadata.get("before", MISSING)
        if before is not MISSING and filled.get(f.name) is None:
            filled[f.name] = before(saved) if callable(before) else before
    return filled
