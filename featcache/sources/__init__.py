"""Datasets the teacher reads: LeRobot v3.0, v2.1 and v2.0 (local or from the hub), RLDS folders (local), and the
presets in ``datasets.toml``."""

from featcache.sources.base import DatasetInfo, Episode, FrameSource, SourceSpec
from featcache.sources.lerobot import LeRobotSource, open_source
from featcache.sources.registry import DatasetPreset, dataset_presets, resolve_source
from featcache.sources.rlds import RLDSSource

__all__ = [
    "DatasetInfo",
    "DatasetPreset",
    "Episode",
    "FrameSource",
    "LeRobotSource",
    "RLDSSource",
    "SourceSpec",
    "dataset_presets",
    "open_source",
    "resolve_source",
]
