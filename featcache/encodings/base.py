"""A row encoding: how an array's rows are stored where that is not as its kind's own dtype, behind one interface
(in the shape of zarr's ``ArrayArrayCodec``), so the store's writer and reader, verify, convert, the runner and a
trainer's target reader ask the encoding and never which encoding it is.

An encoding may keep a state per camera (int8: the quantiser): fitted on the camera's first valid rows, written
once as the encoding's ``state_file`` in the array's folder, named by its ``digest`` in every shard record, and
what every later row is encoded and decoded with. Numpy only; ``decode_torch`` imports torch where it runs.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Protocol

import numpy as np

__all__ = ["ENCODINGS", "OWN_DTYPE", "EncodingState", "RowEncoding", "register_encoding"]

# ``--target-dtype``'s default: each kind's own dtype (features float16, latent actions uint8 codes); the name is
# the features' own, kept as the option has always spelt it.
OWN_DTYPE = "float16"


class EncodingState(Protocol):
    """What an encoding fitted on a camera's first rows (int8: ``featcache.quantise.Int8Quantiser``)."""

    @property
    def digest(self) -> str: ...

    def to_json(self) -> str: ...


class RowEncoding(ABC):
    """One way of storing rows. ``state`` arguments are the camera's ``EncodingState`` (None: an encoding without
    one, or a camera whose state is not fixed yet, whose rows are then all invalid)."""

    name: str  # what a layout's ``dtype`` and ``--target-dtype`` say
    dtype: str  # the Zarr array's
    fill_value: float | int  # what rows never written hold
    invalid: str  # what an invalid stored row holds, for messages
    stored_as: str = ""  # for ``featcache inspect``: what a stored row is, where not a row as served
    stores_rows_as_served: bool = False  # stored bytes are the served rows: readers read them without decoding
    state_file: str | None = None  # the per-camera state's file in the array's folder; None: no state
    state_name: str = "state"  # what the state is called in messages

    @property
    def needs_first_shard(self) -> bool:
        """Whether each camera's first shard is written alone, before any other: its rows fix the state every
        later shard of the camera is encoded with."""
        return self.state_file is not None

    def check_row_shape(self, row_shape: tuple[int, ...]) -> None:
        """Raise ``StoreError`` for rows this encoding cannot store."""

    @abstractmethod
    def stored_row_shape(self, row_shape: tuple[int, ...]) -> tuple[int, ...]:
        """A row as the shard files hold it, for rows of ``row_shape``."""

    @abstractmethod
    def invalid_rows(self, stored: np.ndarray) -> np.ndarray:
        """Per stored row of ``[n, *stored_row_shape]``: True where it is not one a reader may be served."""

    def fit(self, rows: np.ndarray) -> EncodingState | None:
        """The state of a camera whose first rows (``[n, *row_shape]``, non-finite where quarantined) these are;
        None where the encoding keeps none, or where no row is valid yet."""
        return None

    def read_state(self, data: Any, where: str, row_shape: tuple[int, ...]) -> EncodingState:
        """The state a ``state_file`` holds (parsed JSON, of any type), for rows of ``row_shape``, checked for sense;
        ``ValueError`` naming ``where`` if it is not one."""
        raise ValueError(f"{where}: the {self.name} encoding keeps no state")

    @abstractmethod
    def encode(self, rows: np.ndarray, state: EncodingState | None) -> np.ndarray:
        """Rows ``[n, *row_shape]`` as stored; non-finite rows (quarantined episodes) become the fill value."""

    @abstractmethod
    def decode(self, stored: np.ndarray, state: EncodingState | None) -> np.ndarray:
        """Stored rows → rows as served (the kind's dtype)."""

    @abstractmethod
    def decode_torch(self, stored: Any, state: EncodingState | None) -> Any:
        """``decode`` on a torch tensor of stored rows, on its device (a trainer copies the stored bytes)."""


ENCODINGS: dict[str, RowEncoding] = {}


def register_encoding(encoding: RowEncoding) -> RowEncoding:
    if encoding.name in ENCODINGS:
        raise ValueError(f"row encoding {encoding.name!r} is already registered")
    ENCODINGS[encoding.name] = encoding
    return encoding
