"""Datasets the teacher reads: LeRobot v3.0, v2.1 and v2.0 (local or from the hub), and the presets in
``datasets.toml``."""

from featcache.sources.base import DatasetInfo, Episode, FrameSource, SourceSpec
from featcache.sources.lerobot import LeRobotSource, open_source
from featcache.sources.registry import DatasetPreset, dataset_presets, resolve_source

__all__ = [
    "DatasetInfo",
    "DatasetPreset",
    "Episode",
    "FrameSource",
    "LeRobotSource",
    "SourceSpec",
    "dataset_presets",
    "open_source",
    "resolve_source",
]
