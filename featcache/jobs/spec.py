"""Job specs: one TOML file per store. Its sections are the extraction options (``featcache.options``): the same
names and defaults as ``featcache extract`` and the Python API."""

from __future__ import annotations

import functools
import os
import re
import tomllib
import types
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Union, get_args, get_origin, get_type_hints

from featcache.errors import BadInputError
from featcache.options import ExtractOptions, SourceOptions, TeacherOptions, VerifyOptions

__all__ = ["JobSpec", "load_job_spec", "spec_keys"]

_UNEXPANDED = re.compile(r"\$\{?(\w+)")
_OPTION_CLASSES = {"source": SourceOptions, "teacher": TeacherOptions, "extract": ExtractOptions, "verify": VerifyOptions}
SECTIONS = ("source", "teacher", "store", "cluster", "verify", "errors")


@dataclass(frozen=True)
class JobSpec:
    path: str
    source: SourceOptions
    teacher: TeacherOptions
    extract: ExtractOptions
    verify: VerifyOptions

    @property
    def store(self) -> str:
        return self.extract.out


def spec_keys() -> dict[tuple[str, str], tuple[str, Any]]:
    """``(section, key)`` → ``(option class name, field)`` for every option a job spec takes."""
    keys = {}
    for group, cls in _OPTION_CLASSES.items():
        for f in fields(cls):
            section = f.metadata.get("section")
            if section:
                keys[(section, f.metadata.get("key", f.name))] = (group, f)
    return keys


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)


_NAMES = {bool: ("true or false", "booleans"), int: ("a whole number", "whole numbers"), float: ("a number", "numbers"),
          str: ("a string", "strings")}  # fmt: skip


def _type_name(kind: Any) -> str:
    if get_origin(kind) is tuple:
        return f"a list of {_NAMES.get(get_args(kind)[0], ('', str(get_args(kind)[0])))[1]}"
    return _NAMES.get(kind, (str(kind),))[0]


def _fits(value: Any, kind: Any) -> bool:
    if get_origin(kind) is tuple:
        items = get_args(kind)
        item = items[0]
        return isinstance(value, list) and all(_fits(v, item) for v in value) and (
            items[-1] is Ellipsis or len(value) == len(items)
        )
    if kind is bool:
        return isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    return isinstance(value, kind)


def _check_type(value: Any, hint: Any, f: Any, where: str) -> None:
    """Refuse a spec value of another type than its option's, before anything runs: TOML's ``"4"`` is not ``4``,
    ``true`` is not a worker count, and a string is not a list of cameras."""
    if "type" in f.metadata:  # an option that parses its own values (a grid: [16, 16] or "16x16")
        return
    optional = get_origin(hint) in (Union, types.UnionType)
    kinds = [k for k in get_args(hint) if k is not type(None)] if optional else [hint]
    if not any(_fits(value, kind) for kind in kinds):
        wanted = " or ".join(_type_name(k) for k in kinds)
        raise BadInputError(f"{where} must be {wanted}, got {value!r}")


def _expand(value: Any, where: str, base: Path, is_path: bool) -> Any:
    if isinstance(value, list):
        return tuple(_expand(v, where, base, False) for v in value)
    if not isinstance(value, str):
        return value
    if "\x00" in value:
        raise BadInputError(f"{where} holds a NUL character")
    expanded = os.path.expandvars(value)
    unset = _UNEXPANDED.search(expanded)
    if unset:
        raise BadInputError(f"{where}: environment variable {unset[1]} is not set")
    if expanded == "":
        return None
    if is_path and not Path(expanded).is_absolute():
        return str((base / expanded).resolve())
    return expanded


def load_job_spec(path: str | Path) -> JobSpec:
    """Read and check a job spec. Paths are relative to the spec's folder; ``$VAR``/``${VAR}`` are expanded."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise BadInputError(f"job spec not found: {path}") from None
    except UnicodeDecodeError as err:
        raise BadInputError(f"job spec {path} is not UTF-8 text (byte {err.start} is {err.object[err.start]:#04x})") from None
    except OSError as err:
        raise BadInputError(f"cannot read job spec {path}: {err.strerror or err}") from None
    except tomllib.TOMLDecodeError as err:
        raise BadInputError(f"job spec {path} is not valid TOML: {err}") from None
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise BadInputError(f"{path}: unknown section [{unknown[0]}]; sections are {', '.join(SECTIONS)}")
    keys = spec_keys()
    values: dict[str, dict[str, Any]] = {group: {} for group in _OPTION_CLASSES}
    for section in SECTIONS:
        for key, value in data.get(section, {}).items():
            if (section, key) not in keys:
                known = sorted(k for s, k in keys if s == section)
                raise BadInputError(f"{path}: unknown key {section}.{key}; [{section}] takes {', '.join(known)}")
            group, f = keys[(section, key)]
            where = f"{path}: {section}.{key}"
            _check_type(value, _hints(_OPTION_CLASSES[group])[f.name], f, where)
            values[group][f.name] = _expand(value, where, path.parent, f.metadata.get("path", False))
    if not values["extract"].get("out"):
        raise BadInputError(f"{path}: [store] path is required")
    try:
        built = {group: cls(**values[group]) for group, cls in _OPTION_CLASSES.items()}
    except BadInputError as err:
        raise BadInputError(f"{path}: {err}") from None
    except TypeError as err:
        raise BadInputError(f"{path}: {err}") from None
    return JobSpec(path=str(path), **built)
