"""A frame's action tokens: UniVLA's latent actions, or OpenVLA's bins of a continuous action.

``--actions latent``: four codes 0..15 per frame, each the token ``<ACT_code>``. Where the codes come from is a
``CodeSource``: the store's ``latent_actions`` array (``StoreCodes``, cached by ``featcache extract --teacher
univla-lam``), or a dataset column (``ColumnCodes``, ``--action-column``). ``--actions bins``: each dimension of a continuous column cut into 256 uniform bins between its
1st and 99th percentile, bin ``k`` being token ``bins_start + k`` (the 256 ids before ``<PAD>``).

Both are small frozen dataclasses: DataLoader workers receive them pickled.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Protocol

import numpy as np

from featcache import LATENT_ACTIONS, FeatureStore, SourceSpec, open_source, open_store
from glad_train.data.tokens import NUM_BINS
from glad_train.errors import ConfigError

__all__ = [
    "CODES_PER_FRAME",
    "ActionTokens",
    "BinnedActions",
    "CodeSource",
    "ColumnCodes",
    "LatentActions",
    "StoreCodes",
]

CODES_PER_FRAME = 4  # UniVLA's latent action model gives four codes per frame


class CodeSource(Protocol):
    """Where each frame's latent-action codes come from."""

    def codes(self, index: int, row: Mapping[str, Any]) -> np.ndarray:
        """The codes of global frame ``index``; ``row`` is that frame's dataset row (a source may ignore it)."""
        ...


class ActionTokens(Protocol):
    """A frame's action token ids, the part of the sample the action loss is on (with the closing ``</s>``)."""

    def token_ids(self, index: int, row: Mapping[str, Any]) -> np.ndarray: ...


def _column(row: Mapping[str, Any], column: str) -> np.ndarray:
    if column not in row:
        raise ConfigError(f"the dataset has no column {column!r} (--action-column); it has {', '.join(sorted(row))}")
    return np.asarray(row[column])


@dataclass(frozen=True)
class ColumnCodes:
    """Codes stored in a dataset column, one row of ``CODES_PER_FRAME`` integers per frame."""

    column: str

    def codes(self, index: int, row: Mapping[str, Any]) -> np.ndarray:
        return _column(row, self.column)

    def check(self, root: str) -> None:
        """Refuse, before training, a column of the dataset at ``root`` that holds continuous actions, not codes."""
        values = np.asarray(open_source(SourceSpec(root=root)).column(self.column))
        if values.dtype.kind == "f" and not np.array_equal(values, np.round(values)):
            raise ConfigError(f"--action-column {self.column!r} of the dataset at {root} holds float values, not "
                              f"latent codes ({CODES_PER_FRAME} integers per frame): continuous actions: add "
                              "--actions bins")  # fmt: skip


@lru_cache(maxsize=4)
def _codes_of(cache: str, verify_checksums: bool) -> FeatureStore:
    # Once per process: each DataLoader worker opens the store on its first sample, with its own descriptors.
    return open_store(cache, verify_checksums=verify_checksums, array=LATENT_ACTIONS)


@dataclass(frozen=True)
class StoreCodes:
    """Codes cached in a store's ``latent_actions`` array: served only as the store serves any row (published,
    recorded, checksummed, not quarantined)."""

    cache: str
    camera: str
    verify_checksums: bool = True

    def codes(self, index: int, row: Mapping[str, Any]) -> np.ndarray:
        return _codes_of(self.cache, self.verify_checksums).targets(self.camera, [index])[0]


@dataclass(frozen=True)
class LatentActions:
    """UniVLA's latent actions: the frame's four codes, each as its ``<ACT_code>`` token."""

    source: CodeSource
    act_ids: tuple[int, ...]  # the token of code 0, 1, …

    def token_ids(self, index: int, row: Mapping[str, Any]) -> np.ndarray:
        raw = np.asarray(self.source.codes(index, row)).reshape(-1)
        codes = raw.astype(np.int64)
        valid = raw.size == CODES_PER_FRAME and np.array_equal(codes, raw)
        if not valid or codes.min() < 0 or codes.max() >= len(self.act_ids):
            continuous = raw.size and not np.array_equal(codes, raw)
            raise ConfigError(
                f"frame {index}: latent actions are {CODES_PER_FRAME} integer codes in 0..{len(self.act_ids) - 1}, "
                f"got {raw.tolist()}" + ("; continuous actions: add --actions bins" if continuous else "")
            )
        return np.asarray(self.act_ids, dtype=np.int64)[codes]


@dataclass(frozen=True)
class BinnedActions:
    """OpenVLA's actions: each dimension of ``column`` in ``NUM_BINS`` uniform bins between ``low`` and ``high``
    (values outside are clipped)."""

    column: str
    bins_start: int  # the token of bin 0
    low: tuple[float, ...]
    high: tuple[float, ...]

    def __post_init__(self) -> None:
        if self.bins_start < 3:  # the bins would take <unk>, BOS or EOS
            raise ConfigError(f"the tokenizer has too few ids for {NUM_BINS} action bins before <PAD>")
        if len(self.low) != len(self.high):
            raise ConfigError(f"bin bounds of {len(self.low)} and {len(self.high)} dimensions")

    def encode(self, action: np.ndarray) -> np.ndarray:
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        low, high = np.asarray(self.low), np.asarray(self.high)
        if action.shape != low.shape:
            raise ConfigError(f"{self.column!r} has {action.size} dimensions, its bin bounds {low.size}")
        span = np.where(high > low, high - low, 1.0)
        unit = np.clip((action - low) / span, 0.0, 1.0)
        return np.minimum((unit * NUM_BINS).astype(np.int64), NUM_BINS - 1) + self.bins_start

    def decode(self, token_ids: np.ndarray) -> np.ndarray:
        """Bin centres, from token ids."""
        bins = np.clip(np.asarray(token_ids, dtype=np.int64) - self.bins_start, 0, NUM_BINS - 1)
        low, high = np.asarray(self.low), np.asarray(self.high)
        return low + (bins + 0.5) / NUM_BINS * (high - low)

    def token_ids(self, index: int, row: Mapping[str, Any]) -> np.ndarray:
        return self.encode(_column(row, self.column))
