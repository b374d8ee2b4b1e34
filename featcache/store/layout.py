"""The on-disk layout of a feature store: names, shapes, sharding, where the bookkeeping lives. Pure: no I/O.

Specified in docs/store-format.md; reader and writer both format the names here.
"""

from __future__ import annotations

import os
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from featcache.arrays import COMPRESSORS, FEATURES, ArrayKind, array_kind
from featcache.encodings import RowEncoding
from featcache.errors import StoreError
from featcache.fsutil import TEMP_SUFFIX

__all__ = [
    "DATASET_FILES",
    "EPISODE_INDEX",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "FRAME_INDEX",
    "INDEX_CHUNK",
    "METADATA",
    "OLD_SUFFIX",
    "PARTIAL_SUFFIX",
    "PENDING_SUFFIX",
    "PROVENANCE_ATTR",
    "READABLE_VERSIONS",
    "RECORDS",
    "STAGING_SUFFIX",
    "TEMP_SUFFIX",
    "StoreLayout",
    "lock_path",
    "old_path",
    "private_name",
    "rebuild_path",
    "staging_path",
    "swap_marker_path",
    "write_probe_name",
]

FORMAT_NAME = "glad-featcache"
FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
PROVENANCE_ATTR = "featcache"
# A store holds arrays of the kinds of featcache.arrays, each per camera and each with its own teacher, provenance and
# records. Version 3 stores may hold several; versions 1 and 2 hold only features.
EPISODE_INDEX = "episode_index"
FRAME_INDEX = "frame_index"
# Version 2 keeps each array's bookkeeping inside the array's own folder, where Zarr never lists, so zarr tools and
# xarray see only cameras and arrays. Version 1 kept completion records in a root folder ``_featcache/shards``.
RECORDS_DIR_V1 = "_featcache/shards"
INDEX_CHUNK = 65536

# Every name a store folder, or the folder beside it, holds besides Zarr's own chunk keys: formatted here only.
METADATA = "zarr.json"  # Zarr's, of the root, of each camera group and of each array
RECORDS = "_records"  # in an array's folder: one completion record per shard, {shard:08d}.json
PENDING_SUFFIX = ".next.json"  # a record announcing the file about to replace a recorded shard's
VERIFIED = "_verified"  # in an array's folder: one verification record per shard
# In an array's folder, where its encoding keeps a state per camera: ``RowEncoding.state_file`` (int8's quantiser,
# ``_quantiser.json``), the encoding's own name for its own format.
DATASET_FILES = "dataset-files.json"  # in the store: the dataset files last hashed (featcache.sources.content)
PARTIAL_SUFFIX = ".partial"  # a shard file being written, renamed into place once durable
WRITE_PROBE = ".write-probe"  # a writer's proof that the store is writable, removed at once
# TEMP_SUFFIX (featcache.fsutil, which writes them): a JSON file being written, renamed into place once durable.
# Beside the store, in its parent folder:
REBUILD_SUFFIX = ".rebuild"  # .NAME.rebuild: a replacement being built (--overwrite, --rebuild)
STAGING_SUFFIX = ".creating"  # .NAME.TAG.creating: a new store being built, renamed into place once laid out
OLD_SUFFIX = ".old"  # .NAME.TAG.old: a replaced store, until it is deleted
SWAP_MARKER_SUFFIX = ".swapping.json"  # .NAME.swapping.json: names the replacement while a swap is under way
LOCK_SUFFIX = ".lock"  # NAME.lock: the writers' lock


@dataclass(frozen=True)
class StoreLayout:
    """One array of a store: ``[num_frames, *row_shape]`` per camera, sharded ``frames_per_shard`` rows a file."""

    cameras: tuple[str, ...]
    num_frames: int
    row_shape: tuple[int, ...]
    frames_per_shard: int = 64
    dtype: str | None = None  # the kind's, or one of its encodings (featcache.arrays): what its rows are stored as
    compressor: str = "none"
    array: str = field(kw_only=True)  # the kind of ``featcache.arrays`` its rows are

    def __post_init__(self) -> None:
        object.__setattr__(self, "row_shape", tuple(int(n) for n in self.row_shape))
        self.kind.check_row_shape(self.row_shape)
        if self.dtype is None:
            object.__setattr__(self, "dtype", self.kind.dtype)
        self.encoding.check_row_shape(self.row_shape)
        if not self.cameras:
            raise StoreError("a store needs at least one camera")
        for camera in self.cameras:
            if not camera or "/" in camera or camera.startswith("_"):
                raise StoreError(f"camera name {camera!r} cannot be a store group name")
        if self.frames_per_shard < 1:
            raise StoreError(f"frames_per_shard must be >= 1, got {self.frames_per_shard}")
        if self.compressor not in COMPRESSORS:
            raise StoreError(f"unknown compressor {self.compressor!r}; choose from {', '.join(COMPRESSORS)}")

    @property
    def kind(self) -> ArrayKind:
        return array_kind(self.array)

    @property
    def encoding(self) -> RowEncoding:
        return self.kind.encoding(self.dtype)

    @property
    def stored_dtype(self) -> str:
        return self.encoding.dtype

    @property
    def stored_row_shape(self) -> tuple[int, ...]:
        """A row as the shard files hold it (``row_shape`` is what readers are served)."""
        return tuple(self.encoding.stored_row_shape(self.row_shape))

    @property
    def num_patches(self) -> int:
        return self._feature_rows()[0]

    @property
    def feature_dim(self) -> int:
        return self._feature_rows()[1]

    def _feature_rows(self) -> tuple[int, int]:
        if len(self.row_shape) != 2:
            raise StoreError(f"the {self.array} array's rows are {list(self.row_shape)}, not [patches, channels]")
        return self.row_shape[0], self.row_shape[1]

    @property
    def num_shards(self) -> int:
        return -(-self.num_frames // self.frames_per_shard)

    def shard_range(self, shard: int) -> tuple[int, int]:
        """Global frame indices ``[start, stop)`` of a shard."""
        if not 0 <= shard < self.num_shards:
            raise StoreError(f"shard {shard} out of range (store has {self.num_shards})")
        start = shard * self.frames_per_shard
        return start, min(start + self.frames_per_shard, self.num_frames)

    def shard_of(self, frame: int) -> int:
        return frame // self.frames_per_shard

    def array_path(self, camera: str) -> str:
        return f"{camera}/{self.array}"

    def chunk_key(self, shard: int) -> str:
        """A shard's key inside its array (default chunk key encoding, '/' separator)."""
        return "c/" + "/".join([str(shard)] + ["0"] * len(self.row_shape))

    def shard_key(self, camera: str, shard: int) -> str:
        """The Zarr store key of a shard file."""
        return f"{self.array_path(camera)}/{self.chunk_key(shard)}"

    def records_dir(self, camera: str, version: int = FORMAT_VERSION) -> str:
        """The folder of a camera's shard completion records."""
        return f"{RECORDS_DIR_V1}/{camera}" if version == 1 else f"{self.array_path(camera)}/{RECORDS}"

    def record_path(self, camera: str, shard: int, version: int = FORMAT_VERSION) -> str:
        return f"{self.records_dir(camera, version)}/{shard:08d}.json"

    def pending_record_path(self, camera: str, shard: int) -> str:
        """The record of a shard file about to replace the recorded one (a shard that grew or is recomputed)."""
        return f"{self.records_dir(camera)}/{shard:08d}{PENDING_SUFFIX}"

    def state_path(self, camera: str) -> str:
        """The camera's encoding state (``RowEncoding.state_file``: int8's quantiser), fixed by its first shard."""
        if self.encoding.state_file is None:
            raise StoreError(f"the {self.array} array's rows ({self.dtype}) are stored without a state")
        return f"{self.array_path(camera)}/{self.encoding.state_file}"

    def verified_path(self, camera: str, shard: int) -> str:
        """Proof that a shard's recorded bytes passed verification (``featcache run`` publishes only those)."""
        return f"{self.array_path(camera)}/{VERIFIED}/{shard:08d}.json"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self) | {"cameras": list(self.cameras), "row_shape": list(self.row_shape)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> StoreLayout:
        data = dict(data)
        if "row_shape" not in data:  # versions 1 and 2 named the two sizes of a features row
            data["row_shape"] = (data.pop("num_patches"), data.pop("feature_dim"))
        data.setdefault("array", FEATURES)  # versions 1 and 2 hold only features
        return cls(**(data | {"cameras": tuple(data["cameras"])}))


def private_name(name: str, suffix: str) -> str:
    """A name beside ``name`` that only this thread of this process writes (a file in the making)."""
    return f"{name}.{os.getpid()}-{threading.get_ident()}{suffix}"


def write_probe_name() -> str:
    return private_name(WRITE_PROBE, TEMP_SUFFIX)


def rebuild_path(store: str | Path) -> Path:
    """Where a replacement store is built (and resumed) before it is swapped in."""
    store = Path(store)
    return store.with_name(f".{store.name}{REBUILD_SUFFIX}")


def staging_path(store: Path, tag: str) -> Path:
    """Where a new store is laid out before it is renamed to ``store``."""
    return store.with_name(f".{store.name}.{tag}{STAGING_SUFFIX}")


def old_path(store: Path, tag: str) -> Path:
    """Where a replaced store waits to be deleted."""
    return store.with_name(f".{store.name}.{tag}{OLD_SUFFIX}")


def swap_marker_path(store: Path) -> Path:
    return store.with_name(f".{store.name}{SWAP_MARKER_SUFFIX}")


def lock_path(store: str | Path) -> Path:
    """The writers' lock, beside the store so that it outlives a store being replaced; a replacement being built
    beside a store shares that store's lock."""
    store = Path(store)
    name = store.name
    if name.startswith(".") and name.endswith(REBUILD_SUFFIX):
        name = name[1 : -len(REBUILD_SUFFIX)]
    return store.with_name(name + LOCK_SUFFIX)
