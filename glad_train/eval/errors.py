"""Errors of the evaluation. Each is a ``GladTrainError`` (so a ``FeatcacheError``): the CLI reports it in one line."""

from __future__ import annotations

from glad_train.errors import ConfigError, GladTrainError

__all__ = ["EvalConfigError", "EvalError", "SimulatorError"]


class EvalError(GladTrainError):
    """An evaluation cannot go on: its export, its output folder or a worker failed."""


class EvalConfigError(EvalError, ConfigError):
    """Options or an output folder that cannot work together (exit 2, as bad input)."""


class SimulatorError(EvalConfigError):
    """LIBERO is not installed, or its renderer cannot start: the line says what to install or set."""
