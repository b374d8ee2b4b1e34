"""Datasets the teacher reads: LeRobot v3.0, v2.1 and v2.0 (local or from the hub), RLDS folders (local), and the
presets in ``datasets.toml``. Each format is a ``FrameSource`` registered with ``register_source_format``
(``featcache.sources.formats``); importing this package registers the formats featcache ships."""

from featcache.sources.base import DatasetInfo, Episode, FrameSource, SourceSpec
from featcache.sources.formats import SourceFormat, open_source, register_source_format, source_formats
from featcache.sources.lerobot import LeRobotSource
from featcache.sources.registry import DatasetPreset, dataset_presets, resolve_source
from featcache.sources.rlds import RLDSSource

__all__ = [
    "DatasetInfo",
    "DatasetPreset",
    "Episode",
    "FrameSource",
    "LeRobotSource",
    "RLDSSource",
    "SourceFormat",
    "SourceSpec",
    "dataset_presets",
    "open_source",
    "register_source_format",
    "resolve_source",
    "source_formats",
]
