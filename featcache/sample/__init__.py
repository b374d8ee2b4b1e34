"""Procedural sample datasets: scripted tabletop episodes, drawn with OpenCV, written as LeRobot v3.0 by lerobot, or
as LeRobot v2.1/v2.0 or RLDS (``formats``).

They give the demo, the tests and the benchmarks real datasets without downloading any. Everything is a pure
function of ``(seed, episode_index)``, so the same call always writes the same frames. ``scenes`` scripts what
happens in an episode, ``render`` draws it, ``dataset`` writes it with lerobot's own writer,
``lerobot_v2`` and ``rlds`` in the older and TFDS layouts.
"""

from featcache.sample.dataset import (
    DEFAULT_CAMERAS,
    DEFAULT_LENGTHS,
    CameraStorage,
    append_sample_episodes,
    scheduling_kept,
    write_sample_dataset,
)
from featcache.sample.formats import SAMPLE_FORMATS, write_sample
from featcache.sample.scenes import ACTION_NAMES, STATE_NAMES

__all__ = [
    "ACTION_NAMES",
    "DEFAULT_CAMERAS",
    "DEFAULT_LENGTHS",
    "SAMPLE_FORMATS",
    "STATE_NAMES",
    "CameraStorage",
    "append_sample_episodes",
    "scheduling_kept",
    "write_sample",
    "write_sample_dataset",
]
