"""Errors users can catch. Every error the CLI reports is a ``FeatcacheError``."""

from __future__ import annotations

__all__ = [
    "listed",
    "FeatcacheError",
    "BadInputError",
    "LockHeldError",
    "DamagedStoreError",
    "DatasetChangedError",
    "TeacherError",
    "NonFiniteTargetsError",
    "WeightsMismatchError",
    "SourceError",
    "StoreError",
    "StoreMismatchError",
    "MissingRowsError",
    "MissingArrayError",
]


class FeatcacheError(Exception):
    """Base of every error featcache raises on purpose. ``exit_code`` is what the CLI exits with."""

    exit_code = 1


class BadInputError(FeatcacheError):
    """The dataset, the options or the configuration cannot be used as given."""

    exit_code = 2


class LockHeldError(FeatcacheError):
    """Another live process holds the store's lock."""

    exit_code = 75  # EX_TEMPFAIL: try again later


class TeacherError(BadInputError):
    """The teacher cannot be built or run with these settings."""


class WeightsMismatchError(TeacherError):
    """A checkpoint does not fit the teacher's configuration."""


class NonFiniteTargetsError(FeatcacheError):
    """The teacher produced NaN/Inf (or values beyond float16's range); nothing of it is stored."""


class SourceError(BadInputError):
    """A dataset cannot be read: missing files, bad metadata, unknown camera."""


class StoreError(FeatcacheError):
    """A feature store cannot be created, written or read."""


class StoreMismatchError(StoreError):
    """An existing store was made from other settings than the ones asked for."""

    exit_code = 2


class DamagedStoreError(StoreMismatchError):
    """A folder featcache wrote whose provenance or metadata cannot be trusted: readers refuse it; ``--overwrite``
    (``featcache run --rebuild``) replaces it."""


class DatasetChangedError(StoreMismatchError):
    """Episodes a store was made from are no longer the dataset's."""


class MissingRowsError(StoreError, KeyError):
    """Rows were asked for that the store has not (completely) written."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class MissingArrayError(StoreError):
    """A store holds no array of the kind asked for (say, latent actions never extracted into it)."""


MAX_LISTED = 8


def listed(values) -> str:
    """Values for a one-line message: the first ``MAX_LISTED``, and how many there are in all."""
    values = list(values)
    more = f", … ({len(values)} in all)" if len(values) > MAX_LISTED else ""
    return ", ".join(str(v) for v in values[:MAX_LISTED]) + more
