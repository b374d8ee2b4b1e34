"""``--target-dtype int8``: rows rotated and quantised per token (``featcache.quantise``), half a float16 row's
bytes; each camera's quantiser (its mean and rotation) is fitted on the camera's first valid rows."""

from __future__ import annotations

from typing import Any

import numpy as np

from featcache.encodings.base import RowEncoding, register_encoding
from featcache.errors import StoreError
from featcache.quantise import ROTATION_SEED, SCALE_BYTES, UNWRITTEN_CODE, Int8Quantiser, dequantise_torch

__all__ = ["INT8", "Int8Encoding"]


def _valid(rows: np.ndarray) -> np.ndarray:
    return np.isfinite(rows.reshape(len(rows), -1)).all(axis=1)


class Int8Encoding(RowEncoding):
    """A stored row is ``[tokens, D + 2]`` int8: each token's codes, then its float16 scale's two bytes."""

    name = "int8"
    dtype = "int8"
    fill_value = UNWRITTEN_CODE  # codes are clipped to ±127
    invalid = "unwritten codes or a non-finite scale"
    stored_as = "codes and a float16 scale per token"
    state_file = "_quantiser.json"
    state_name = "quantiser"

    def check_row_shape(self, row_shape: tuple[int, ...]) -> None:
        width = row_shape[-1]
        if width & (width - 1):
            raise StoreError(f"{self.name} rows are rotated by a Hadamard matrix: their width must be a power of two, "
                             f"not {width}")  # fmt: skip

    def stored_row_shape(self, row_shape: tuple[int, ...]) -> tuple[int, ...]:
        return (*row_shape[:-1], row_shape[-1] + SCALE_BYTES)

    def invalid_rows(self, stored: np.ndarray) -> np.ndarray:
        codes = stored[..., :-SCALE_BYTES]
        scales = np.ascontiguousarray(stored[..., -SCALE_BYTES:]).view("<f2")
        return ((codes == UNWRITTEN_CODE).reshape(len(stored), -1).any(axis=1)
                | ~np.isfinite(scales).reshape(len(stored), -1).all(axis=1))  # fmt: skip

    def fit(self, rows: np.ndarray) -> Int8Quantiser | None:
        valid = _valid(rows)
        return Int8Quantiser.fit(rows[valid], ROTATION_SEED) if valid.any() else None

    def read_state(self, data: Any, where: str, row_shape: tuple[int, ...]) -> Int8Quantiser:
        return Int8Quantiser.from_dict(data, where, width=row_shape[-1])

    def encode(self, rows: np.ndarray, state: Int8Quantiser | None) -> np.ndarray:
        valid = _valid(rows)
        encoded = np.full((len(rows), *self.stored_row_shape(rows.shape[1:])), self.fill_value, dtype=self.dtype)
        if valid.any():
            if state is None:
                raise StoreError("int8 rows cannot be encoded before the camera's quantiser is fixed")
            encoded[valid] = state.encode(rows[valid])
        return encoded

    def decode(self, stored: np.ndarray, state: Int8Quantiser | None) -> np.ndarray:
        return state.decode(stored)

    def decode_torch(self, stored: Any, state: Int8Quantiser | None) -> Any:
        import torch

        codes, scale_bytes = stored[..., :-SCALE_BYTES], stored[..., -SCALE_BYTES:].contiguous()
        scales = scale_bytes.view(torch.float16).squeeze(-1)  # little-endian, as every CUDA and x86 host is
        return dequantise_torch(codes, scales, state).to(torch.float16)


INT8 = register_encoding(Int8Encoding()).name
