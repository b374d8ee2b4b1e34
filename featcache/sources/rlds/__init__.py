"""The RLDS format: TFDS folders of TFRecord shards, read without TensorFlow (``featcache.sources.rlds.source``)."""

from featcache.sources.rlds.source import RLDSSource, is_rlds

__all__ = ["RLDSSource", "is_rlds"]
