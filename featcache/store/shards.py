"""Shard files: their bytes encoded and decoded exactly as Zarr does, and rows read from one open file.

A reader opens a shard file once and keeps the descriptor: the bytes it verified against the shard's record are
the bytes every later row comes from, whatever a writer renames into place meanwhile. So a published shard and its
record are consistent by construction, not by retry timing.

For a store written without compression (the default) a row is one ``preadv`` of its chunk's bytes, located through
the shard's chunk index (an ``(offset, nbytes)`` pair per chunk, then its CRC32C, at the file's end in Zarr's sharding
format): ~10x faster than a one-row read through zarr-python. Any other codec decodes the whole shard through
zarr-python's own codecs, from the same verified bytes.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import google_crc32c
import numpy as np
import zarr
from zarr.codecs import BytesCodec, Crc32cCodec, ShardingCodec
from zarr.core.buffer import default_buffer_prototype

from featcache.errors import StoreError
from featcache.store.layout import METADATA, StoreLayout

__all__ = ["ShardCodec", "ShardFile", "ShardFiles", "direct_layout"]

_ENTRY = np.dtype("<u8")
_MISSING = np.iinfo(np.uint64).max
_CRC32C_BYTES = 4


def _name(setting: object) -> str:
    # Zarr versions differ in giving these settings as enums or as plain strings.
    return str(getattr(setting, "value", setting))


def direct_layout(array: zarr.Array, layout: StoreLayout) -> bool:
    """True where every chunk is stored raw, little-endian, one frame per chunk, indexed at the shard's end."""
    codecs = array.metadata.codecs
    if len(codecs) != 1 or not isinstance(codecs[0], ShardingCodec):
        return False
    sharding = codecs[0]
    return (
        tuple(sharding.chunk_shape) == (1, *layout.stored_row_shape)
        and len(sharding.codecs) == 1
        and isinstance(sharding.codecs[0], BytesCodec)
        and _name(sharding.codecs[0].endian) == "little"
        and [type(c) for c in sharding.index_codecs] == [BytesCodec, Crc32cCodec]
        and _name(sharding.index_location) == "end"
        and np.dtype(layout.stored_dtype).byteorder in ("=", "<", "|")
    )


class ShardCodec:
    """Zarr's own encoding of one shard of an array, in memory: the writer hashes a shard's bytes before
    they replace anything, and a reader decodes exactly the bytes it verified."""

    def __init__(self, array_metadata: bytes, layout: StoreLayout) -> None:
        self.layout = layout
        self._metadata = array_metadata

    def _array(self, contents: dict) -> zarr.Array:
        name = self.layout.array
        contents[f"{name}/{METADATA}"] = default_buffer_prototype().buffer.from_bytes(self._metadata)
        store = zarr.storage.MemoryStore(contents)
        # A shard of quarantined rows only is all fill value; it must still exist to be checksummed and served.
        return zarr.open_array(store, path=name, mode="r+", config={"write_empty_chunks": True})

    def _key(self, shard: int) -> str:
        return f"{self.layout.array}/{self.layout.chunk_key(shard)}"

    def encode(self, shard: int, rows: np.ndarray) -> bytes:
        contents: dict = {}
        start, stop = self.layout.shard_range(shard)
        self._array(contents)[start:stop] = rows.astype(self.layout.stored_dtype, copy=False)
        return contents[self._key(shard)].to_bytes()

    def decode(self, shard: int, data: bytes) -> np.ndarray:
        contents = {self._key(shard): default_buffer_prototype().buffer.from_bytes(data)}
        start, stop = self.layout.shard_range(shard)
        return self._array(contents)[start:stop]


@dataclass
class ShardFile:
    """One open shard file. ``index`` (direct layout) locates each row's bytes; otherwise ``rows`` holds the
    decoded shard, kept only while the file is among the few most recently used."""

    fd: int
    size: int
    index: np.ndarray | None = None

    @classmethod
    def open(cls, path: Path) -> ShardFile:
        fd = os.open(path, os.O_RDONLY)
        return cls(fd, os.fstat(fd).st_size)

    def read_all(self) -> bytes:
        data = os.pread(self.fd, self.size, 0)
        if len(data) != self.size:
            raise OSError(f"short read of a shard file ({len(data)} of {self.size} bytes)")
        return data

    def read_index(self, frames_per_shard: int, where: str) -> np.ndarray:
        """The chunk index at the file's end, its CRC32C checked (as zarr-python checks it)."""
        length = frames_per_shard * 2 * _ENTRY.itemsize + _CRC32C_BYTES
        tail = os.pread(self.fd, length, self.size - length) if self.size >= length else b""
        if len(tail) != length:
            raise StoreError(f"{where} is too short for its chunk index")
        entries, stored = tail[:-_CRC32C_BYTES], tail[-_CRC32C_BYTES:]
        if np.uint32(google_crc32c.value(entries)).tobytes() != stored:
            raise StoreError(f"{where}: its chunk index fails its CRC32C checksum (the file is damaged)")
        self.index = np.frombuffer(entries, _ENTRY).reshape(-1, 2)
        return self.index

    def read_row(self, within: int, out: np.ndarray, where: str) -> None:
        offset, nbytes = self.index[within]
        if offset == _MISSING or nbytes != out.nbytes or offset + nbytes > self.size:
            raise StoreError(f"{where}: row {within} of the shard has no stored chunk")
        if os.preadv(self.fd, [out], int(offset)) != out.nbytes:
            raise StoreError(f"{where}: row {within} of the shard is cut short")

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


class ShardFiles(OrderedDict):
    """Up to ``limit`` open shard files, least recently used closed first."""

    def __init__(self, limit: int) -> None:
        super().__init__()
        self.limit = limit

    def get_open(self, key: tuple[str, int]) -> ShardFile | None:
        found = self.get(key)
        if found is not None:
            self.move_to_end(key)
        return found

    def put(self, key: tuple[str, int], shard_file: ShardFile) -> None:
        self[key] = shard_file
        while len(self) > self.limit:
            _, oldest = self.popitem(last=False)
            oldest.close()

    def close_all(self) -> None:
        for shard_file in self.values():
            shard_file.close()
        self.clear()
