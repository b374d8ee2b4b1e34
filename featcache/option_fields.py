"""How an option is declared, once: a dataclass field that carries its help and where else it appears, from which
the command-line options and the job spec's sections are built (featcache.options).

A field's metadata says where it appears: ``flag`` (its command-line option), ``section`` and ``key`` (its place in
a job spec, docs/operations.md), ``path`` (a spec value relative to the spec's folder).
"""

from __future__ import annotations

from dataclasses import field, fields
from typing import Any

__all__ = ["Options", "option"]


def option(default: Any, help: str, flag: str | None = None, section: str | None = None, **extra: Any) -> Any:
    """A dataclass field with where it appears on the command line and in a job spec."""
    metadata = {"help": help, "flag": flag, "section": section} | extra
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=metadata)
    return field(default=default, metadata=metadata)


class Options:
    @classmethod
    def from_params(cls, params: dict[str, Any]):
        """Build from command-line parameters (or any mapping with these fields' names)."""
        return cls(**{f.name: params[f.name] for f in fields(cls) if f.name in params})
