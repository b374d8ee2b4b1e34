"""The kinds of array a store holds: one declaration each, and every rule about an array asks its kind.

A kind says what its rows are (dtype, rank, dimension names), what marks a row never written (the fill value), which
rows are invalid (the writer refuses a shard holding one, ``verify`` reports it), how a recomputed row is compared
with the stored one, the other ways its rows may be stored (``featcache.encodings``), and how its bytes compress. A
new kind is one ``register_array_kind`` call.

Torch-free and store-free (numpy only), so a teacher, a trainer or a CLI option names an array without loading the
store package.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any

import numpy as np

from featcache.encodings import ENCODINGS, INT8, IdentityEncoding, RowEncoding
from featcache.errors import StoreError

__all__ = [
    "ARRAY_KINDS",
    "COMPRESSORS",
    "FEATURES",
    "LATENT_ACTIONS",
    "PI3_FEATURES",
    "ArrayKind",
    "array_kind",
    "register_array_kind",
]

COMPRESSORS = ("none", "zstd", "blosc")


def _any_not_finite(rows: np.ndarray) -> np.ndarray:
    return ~np.isfinite(rows).reshape(len(rows), -1).all(axis=1)


def _relative_max_error(fresh: np.ndarray, stored: np.ndarray) -> float:
    """The largest error relative to the row's largest value."""
    fresh, stored = fresh.astype(np.float32), stored.astype(np.float32)
    return float(np.abs(fresh - stored).max() / max(np.abs(fresh).max(), 1e-6))


def _fraction_differing(fresh: np.ndarray, stored: np.ndarray) -> float:
    return float(np.mean(fresh != stored))


@dataclass(frozen=True)
class ArrayKind:
    """One kind of store array, laid out per camera as ``[frames, *row_shape]``."""

    name: str
    dtype: str
    dimension_names: tuple[str, ...]  # the frame axis first, then one name per row axis
    fill_value: float | int  # what rows never written hold; no valid row holds it
    invalid: str  # what an invalid row holds, for messages: "NaN/Inf"
    # Per row of ``[n, *row_shape]``: True where the row is not one a reader may be served.
    invalid_rows: Callable[[np.ndarray], np.ndarray]
    # A recomputed row against the stored one: 0 for equal; ``recompute_tolerance`` is the most ``verify`` accepts.
    difference: Callable[[np.ndarray, np.ndarray], float]
    recompute_tolerance: float
    extract_hint: str = ""  # how a store without this array gets one (for the reader's error)
    # Other ways its rows may be stored (``--target-dtype``): names of ``featcache.encodings.ENCODINGS``.
    encodings: tuple[str, ...] = ()

    @property
    def row_rank(self) -> int:
        return len(self.dimension_names) - 1

    @cached_property
    def _own_encoding(self) -> RowEncoding:
        return IdentityEncoding(self.dtype, self.fill_value, self.invalid, self.invalid_rows)

    def encoding(self, dtype: str) -> RowEncoding:
        """How rows of a layout of this kind with ``dtype`` are stored: the kind's own dtype, or one of
        ``encodings``."""
        if dtype == self.dtype:
            return self._own_encoding
        if dtype in self.encodings:
            return ENCODINGS[dtype]
        raise StoreError(f"the {self.name} array holds {' or '.join((self.dtype, *self.encodings))}, not {dtype}")

    def check_row_shape(self, row_shape: tuple[int, ...]) -> None:
        if len(row_shape) != self.row_rank or min(row_shape, default=0) < 1:
            axes = ", ".join(self.dimension_names[1:])
            raise StoreError(f"row shape {list(row_shape)} of {self.name}: expected {self.row_rank} positive sizes ({axes})")

    def compressors(self, compressor: str, dtype: str | None = None) -> Any:
        """Zarr codecs for ``compressor`` (``COMPRESSORS``), tuned to the stored dtype (default the kind's)."""
        import zarr.codecs

        if compressor not in COMPRESSORS:
            raise StoreError(f"unknown compressor {compressor!r}; choose from {', '.join(COMPRESSORS)}")
        itemsize = np.dtype(self.encoding(dtype or self.dtype).dtype).itemsize
        return {
            "none": None,
            "zstd": zarr.codecs.ZstdCodec(level=3),
            # Byte shuffling groups the bytes of each value's position; for one-byte values there is nothing to group.
            "blosc": zarr.codecs.BloscCodec(cname="zstd", clevel=3, typesize=itemsize,
                                            shuffle="shuffle" if itemsize > 1 else "noshuffle"),  # fmt: skip
        }[compressor]


ARRAY_KINDS: dict[str, ArrayKind] = {}


def register_array_kind(kind: ArrayKind) -> ArrayKind:
    if kind.name in ARRAY_KINDS:
        raise ValueError(f"array kind {kind.name!r} is already registered")
    if kind.name.startswith("_") or "/" in kind.name:
        raise ValueError(f"array kind {kind.name!r} cannot be a Zarr array name of a camera group")
    ARRAY_KINDS[kind.name] = kind
    return kind


def array_kind(name: str) -> ArrayKind:
    try:
        return ARRAY_KINDS[name]
    except KeyError:
        raise StoreError(f"unknown store array {name!r}; this featcache knows {', '.join(ARRAY_KINDS)}") from None


FEATURES = register_array_kind(
    ArrayKind(
        name="features",
        dtype="float16",
        dimension_names=("frame", "patch", "channel"),
        fill_value=float("nan"),
        invalid="NaN/Inf",
        invalid_rows=_any_not_finite,
        difference=_relative_max_error,
        recompute_tolerance=1e-2,  # stored float16 against a float32 recomputation: about 1e-3 relative
        extract_hint="extract them with a VGGT teacher (--teacher vggt-1b)",
        encodings=(INT8,),
    )
).name

# Pi3's features (the paper's encoder ablation): VGGT's layout, its own array beside VGGT's in the same store.
PI3_FEATURES = register_array_kind(
    replace(ARRAY_KINDS[FEATURES], name="pi3_features", extract_hint="extract them with --teacher pi3")
).name

LATENT_ACTIONS = register_array_kind(
    ArrayKind(
        name="latent_actions",
        dtype="uint8",
        dimension_names=("frame", "code"),
        fill_value=255,  # no code takes it: a LAM has at most 255 codes (LAMSpec checks)
        invalid="unwritten codes",
        invalid_rows=lambda rows: (rows == 255).reshape(len(rows), -1).any(axis=1),
        difference=_fraction_differing,
        recompute_tolerance=1e-2,
        extract_hint="extract them with --teacher univla-lam",
    )
).name
