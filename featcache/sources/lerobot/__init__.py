"""The LeRobot format: v3.0 and v2.0/v2.1 datasets, local or from the hub (``featcache.sources.lerobot.source``)."""

from featcache.sources.lerobot.source import LeRobotSource, episode_fingerprint

__all__ = ["LeRobotSource", "episode_fingerprint"]
