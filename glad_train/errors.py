"""Errors of the training side. Each is a ``FeatcacheError``, so one ``except`` (and the CLI) catches them all."""

from __future__ import annotations

from featcache import FeatcacheError

__all__ = ["GladTrainError", "ConfigError", "DataMismatchError", "CheckpointError", "TrainingDivergedError"]


class GladTrainError(FeatcacheError):
    """Base of every error glad_train raises on purpose."""


class ConfigError(GladTrainError):
    """Options that cannot work together, or a value out of range."""

    exit_code = 2  # bad input, as featcache's


class DataMismatchError(GladTrainError):
    """The feature store was not made from this dataset, camera or patch grid."""


class CheckpointError(GladTrainError):
    """A checkpoint is missing, unreadable, or was written by a different configuration."""


class TrainingDivergedError(GladTrainError):
    """A step's loss, one of its terms or its gradient norm is not finite: training stopped before that step."""
