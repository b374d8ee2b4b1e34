"""Rows stored as the kind's own dtype: what every array is unless ``--target-dtype`` names another encoding."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from featcache.encodings.base import EncodingState, RowEncoding

__all__ = ["IdentityEncoding"]


class IdentityEncoding(RowEncoding):
    """A kind's own rows, stored and served as they are (the writer's codec casts them to ``dtype``)."""

    stores_rows_as_served = True

    def __init__(self, dtype: str, fill_value: float | int, invalid: str,
                 invalid_rows: Callable[[np.ndarray], np.ndarray]) -> None:  # fmt: skip
        self.name = self.dtype = dtype
        self.fill_value, self.invalid, self._invalid_rows = fill_value, invalid, invalid_rows

    def stored_row_shape(self, row_shape: tuple[int, ...]) -> tuple[int, ...]:
        return tuple(row_shape)

    def invalid_rows(self, stored: np.ndarray) -> np.ndarray:
        return self._invalid_rows(stored)

    def encode(self, rows: np.ndarray, state: EncodingState | None) -> np.ndarray:
        return rows

    def decode(self, stored: np.ndarray, state: EncodingState | None) -> np.ndarray:
        return stored

    def decode_torch(self, stored: Any, state: EncodingState | None) -> Any:
        return stored
