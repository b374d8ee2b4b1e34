"""The dataset formats featcache reads, as registered kinds: a format is one ``register_source_format`` call beside
its ``FrameSource``, and ``open_source`` asks the registry, never a format by name.

A format claims a local folder by what is in it (``detect``); the default format opens what no other claims: a hub
dataset (no folder), or a folder whose refusal it words (``LeRobot``: "no meta/info.json"). A spec naming its format
(``SourceSpec.format``, ``--rlds``) opens that format whatever the folder holds, so a folder that is not of it is
refused by the format's own opener, naming what it lacks.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from featcache.errors import SourceError
from featcache.sources.base import FrameSource, SourceSpec

__all__ = ["DEFAULT_FORMAT", "SourceFormat", "open_source", "register_source_format", "source_format", "source_formats"]

DEFAULT_FORMAT = "lerobot"


@dataclass(frozen=True)
class SourceFormat:
    name: str
    detect: Callable[[Path], bool]  # whether a local folder (as given, user-expanded) is a dataset of this format
    open: Callable[[SourceSpec], FrameSource]


_FORMATS: dict[str, SourceFormat] = {}


def register_source_format(name: str, detect: Callable[[Path], bool],
                           opener: Callable[[SourceSpec], FrameSource]) -> SourceFormat:  # fmt: skip
    """Declare format ``name``: ``detect`` claims a local folder for it, ``opener`` opens a spec of it."""
    if name in _FORMATS:
        raise ValueError(f"source format {name!r} is registered already")
    _FORMATS[name] = SourceFormat(name, detect, opener)
    return _FORMATS[name]


def source_formats() -> dict[str, SourceFormat]:
    return dict(_FORMATS)


def source_format(name: str) -> SourceFormat:
    if name not in _FORMATS:
        raise SourceError(f"unknown dataset format {name!r}; featcache reads: {', '.join(sorted(_FORMATS))}")
    return _FORMATS[name]


def open_source(spec: SourceSpec) -> FrameSource:
    """The source of ``spec``: of the format it names, else of the format that claims its folder, else of the
    default format (a LeRobot dataset, local or from the hub, any version it reads)."""
    if spec.format is not None:
        return source_format(spec.format).open(spec)
    if spec.root is not None:
        root = Path(spec.root).expanduser()
        for kind in _FORMATS.values():
            if kind.name != DEFAULT_FORMAT and kind.detect(root):
                return kind.open(spec)
    return source_format(DEFAULT_FORMAT).open(spec)
