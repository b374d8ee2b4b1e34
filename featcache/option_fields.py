"""How an option is declared, once: a dataclass field that carries its help and where else it appears, from which
the command-line options and the job spec's sections are built (featcache.options).

A field's metadata says where it appears: ``flag`` (its command-line option), ``section`` and ``key`` (its place in
a job spec, docs/operations.md), ``path`` (a spec value relative to the spec's folder); a whole number's ``bounds``
(``(least, most)``) are checked by ``Options.check_bounds`` for the command line, the job spec and the Python API
alike, before anything runs: a value past them would make a store no run can fill, or ask for what no machine has.
"""

from __future__ import annotations

from dataclasses import Field, field, fields
from typing import Any

from featcache.errors import BadInputError

__all__ = ["Options", "option", "option_name"]


def option(default: Any, help: str, flag: str | None = None, section: str | None = None, **extra: Any) -> Any:
    """A dataclass field with where it appears on the command line and in a job spec."""
    metadata = {"help": help, "flag": flag, "section": section} | extra
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=metadata)
    return field(default=default, metadata=metadata)


def option_name(f: Field) -> str:
    """How a refusal names option ``f``: its command-line flag, else its place in a job spec."""
    if f.metadata.get("flag"):
        return f.metadata["flag"].split("/")[0]
    return f"{f.metadata.get('section')}.{f.metadata.get('key', f.name)}"


def _out_of_bounds(f: Field, value: Any) -> str | None:
    """Why ``value`` is not a whole number within ``f``'s declared bounds; None where it is (or unset, or ``f``
    declares none)."""
    bounds = f.metadata.get("bounds")
    if bounds is None or value is None:
        return None
    least, most = bounds
    name = option_name(f)
    if isinstance(value, bool) or not isinstance(value, int):
        return f"{name} must be a whole number, got {value!r}"
    if value < least:
        return f"{name} must be >= {least}, got {value}"
    if value > most:
        return f"{name} must be <= {most}, got {value}"
    return None


class Options:
    @classmethod
    def from_params(cls, params: dict[str, Any]):
        """Build from command-line parameters (or any mapping with these fields' names)."""
        return cls(**{f.name: params[f.name] for f in fields(cls) if f.name in params})

    def check_bounds(self) -> None:
        """Refuse (``BadInputError``, naming the option) a whole number outside its field's declared bounds."""
        for f in fields(self):
            problem = _out_of_bounds(f, getattr(self, f.name))
            if problem:
                raise BadInputError(problem)
