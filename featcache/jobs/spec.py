"""Job specs: one TOML file per store. Its sections are the extraction options (``featcache.options``): the same
names and defaults as ``featcache extract`` and the Python API."""

from __future__ import annotations

import os
import re
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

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


def _expand(value: Any, where: str, base: Path, is_path: bool) -> Any:
    if isinstance(value, list):
        return tuple(_expand(v, where, base, False) for v in value)
    if not isinstance(value, str):
        return value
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
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise BadInputError(f"job spec not found: {path}") from None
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
            values[group][f.name] = _expand(value, f"{path}: {section}.{key}", path.parent, f.metadata.get("path", False))
    if not values["extract"].get("out"):
        raise BadInputError(f"{path}: [store] path is required")
    try:
        built = {group: cls(**values[group]) for group, cls in _OPTION_CLASSES.items()}
    except BadInputError as err:
        raise BadInputError(f"{path}: {err}") from None
    except TypeError as err:
        raise BadInputError(f"{path}: {err}") from None
    return JobSpec(path=str(path), **built)
