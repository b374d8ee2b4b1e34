"""Reading a store: provenance, completeness, and targets that are never wrong, unverified or fill values."""

from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from featcache.arrays import ARRAY_KINDS, FEATURES
from featcache.errors import MissingArrayError, MissingRowsError, StoreError, listed
from featcache.spec import fingerprint
from featcache.store.layout import EPISODE_INDEX, FRAME_INDEX, METADATA, PROVENANCE_ATTR, StoreLayout
from featcache.store.provenance import (
    OpaqueArray,
    Provenance,
    Published,
    QuarantineEntry,
    known_arrays,
    parse_store_attribute,
)
from featcache.fsutil import checksum_fd
from featcache.store.book import Completeness, ShardBook
from featcache.store.records import ShardRecord
from featcache.store.shards import ShardCodec, ShardFile, ShardFiles, direct_layout

__all__ = ["FeatureStore", "open_store", "read_provenance"]

_OPEN_SHARDS = 256
_DECODED_SHARDS = 2


def read_provenance(path: Path) -> tuple[zarr.Group, dict[str, Provenance | OpaqueArray]]:
    """The store's root group and the provenance of each array it holds (``OpaqueArray`` for a kind unknown here)."""
    if not (path / METADATA).is_file():
        raise StoreError(f"{path} is not a Zarr v3 store (no zarr.json)")
    try:
        root = zarr.open_group(zarr.storage.LocalStore(path, read_only=True), mode="r")
    except Exception as err:  # zarr raises several kinds for a broken hierarchy
        raise StoreError(f"cannot open store {path}: {err}") from err
    return root, parse_store_attribute(root.attrs.get(PROVENANCE_ATTR), where=str(path))


def _metadata_digest(metadata: bytes) -> str:
    """An array's metadata, but its shape (growth changes only that): dtype, codecs, chunks, fill value, endianness."""
    return fingerprint({k: v for k, v in json.loads(metadata).items() if k != "shape"})


def _values_digest(values: np.ndarray) -> str:
    return "sha256:" + hashlib.sha256(np.ascontiguousarray(values, dtype="<i8").tobytes()).hexdigest()


class FeatureStore:
    """A read-only view of one array of a store (any kind of ``featcache.arrays``). ``targets`` serves only
    published rows of shards recorded complete, outside quarantined episodes, from shard files checked against their
    records (unless told not to). Each array is published, grown and quarantined on its own; its records are its
    ``book``.

    Owns: the open shard files (checked once each), the decoded shards of a compressed layout, the index arrays."""

    def __init__(self, path: str | Path, verify_checksums: bool = True, *, array: str,
                 check_metadata: bool = True) -> None:  # fmt: skip
        self.path = Path(path)
        self.verify_checksums = verify_checksums
        self._root, held = read_provenance(self.path)
        self.arrays = known_arrays(held)
        # Arrays of kinds a newer featcache wrote: listed, never read here.
        self.opaque_arrays = tuple(sorted(set(held) - set(self.arrays)))
        if array not in self.arrays:
            if array in self.opaque_arrays:
                raise StoreError(f"store {self.path}: its {array} array is of a kind this featcache does not know; "
                                 "read it with the featcache that wrote it")  # fmt: skip
            hint = f"; {ARRAY_KINDS[array].extract_hint}" if array in ARRAY_KINDS else ""
            raise MissingArrayError(
                f"store {self.path} holds no {array} array (it holds {', '.join(sorted(held))}){hint}"
            )
        self.provenance = self.arrays[array]
        self.layout: StoreLayout = self.provenance.layout
        self.book = ShardBook(self.path, self.layout, self.provenance.format_version)
        self._arrays: dict[str, zarr.Array] = {}
        self._open = ShardFiles(_OPEN_SHARDS)
        # (checksum, size) of each shard file hashed, by (camera, shard, inode, size, mtime_ns): a file closed to
        # keep at most _OPEN_SHARDS open is not hashed again when reopened unchanged.
        self._hashed: dict[tuple[str, int, int, int, int], tuple[str, int]] = {}
        self._decoded: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self._direct: dict[str, bool] = {}
        self._codecs: dict[str, ShardCodec] = {}
        self._left_out: dict[str, dict[int, str]] = {
            camera: {q.episode: q.error for q in self.provenance.quarantine if q.camera == camera}
            for camera in self.cameras
        }
        self._indices: dict[tuple[str, str], np.ndarray] = {}
        if self.published is not None and not 0 <= self.published.num_frames <= self.layout.num_frames:
            raise StoreError(f"store {self.path}: its provenance is damaged (published {self.published.num_frames} "
                             f"frames of {self.layout.num_frames})")  # fmt: skip
        if check_metadata:
            self._check_metadata()

    def _check_metadata(self) -> None:
        """Refuse, naming the file, a store whose array metadata or index arrays are not those it was published with
        (an endianness flipped, an index rewritten): the shards' checksums cannot see those."""
        published = self.provenance.published
        if published is None or not published.checks:
            return
        for camera in self.cameras:
            recorded = published.checks.get(camera)
            if recorded is None:
                raise StoreError(f"store {self.path}: its publication records no checks for camera {camera}")
            found = self.index_digests(camera, published.num_frames)
            for name, digest in recorded.items():
                if found.get(name) != digest:
                    what = f"{self.layout.array_path(camera)}/{METADATA}" if name == "metadata" else f"{camera}/{name}"
                    raise StoreError(f"store {self.path}: {what} is not what was published (its digest differs); "
                                     "rebuild the store (--overwrite, or featcache run --rebuild)")  # fmt: skip

    def index_digests(self, camera: str, num_frames: int) -> dict[str, str]:
        """What a reader of ``camera`` checks at open besides the shards: the array's metadata, and the episode and
        frame index of the first ``num_frames`` rows (by value: a grown index keeps the digest of its published
        rows)."""
        metadata = (self.path / self.layout.array_path(camera) / METADATA).read_bytes()
        return {
            "metadata": _metadata_digest(metadata),
            EPISODE_INDEX: _values_digest(self._index(camera, EPISODE_INDEX)[:num_frames]),
            FRAME_INDEX: _values_digest(self._index(camera, FRAME_INDEX)[:num_frames]),
        }

    def _index(self, camera: str, name: str) -> np.ndarray:
        """A camera's whole episode or frame index, read once."""
        key = (self._camera(camera), name)
        if key not in self._indices:
            try:
                self._indices[key] = self._array(camera, name)[:]
            except Exception as err:  # a damaged chunk fails in the codec, in several ways
                raise StoreError(f"store {self.path}: {camera}/{name} cannot be read ({type(err).__name__}: {err}); "
                                 "rebuild the store (--overwrite, or featcache run --rebuild)") from None  # fmt: skip
        return self._indices[key]

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.layout.cameras

    @property
    def published(self) -> Published | None:
        """The state readers are served: ``num_frames``, ``num_episodes``, dataset ``fingerprint``."""
        return self.provenance.published

    @property
    def num_frames(self) -> int:
        """Frames served: those of the last published state (0 before the first publication)."""
        return self.published.num_frames if self.published else 0

    @property
    def quarantine(self) -> tuple[QuarantineEntry, ...]:
        """Episodes left out on purpose (``--on-error skip-episode``)."""
        return self.provenance.quarantine

    def _camera(self, camera: str) -> str:
        return self.book.check_camera(camera)

    def _array(self, camera: str, name: str) -> zarr.Array:
        key = f"{self._camera(camera)}/{name}"
        if key not in self._arrays:
            self._arrays[key] = self._root[key]
        return self._arrays[key]

    def features(self, camera: str) -> zarr.Array:
        """The raw array: rows of unfinished shards hold the fill value (NaN for features). Prefer ``targets``."""
        return self._array(camera, self.layout.array)

    def episode_index(self, camera: str | None = None, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Each row's episode, for rows ``[start, stop)`` (all by default) of ``camera`` (the first by default): from
        the index read at open, or, where it was not (a writer's view), only those rows."""
        camera = camera or self.cameras[0]
        if (self._camera(camera), EPISODE_INDEX) not in self._indices and (start, stop) != (0, None):
            return self._array(camera, EPISODE_INDEX)[start:stop]
        return self._index(camera, EPISODE_INDEX)[start:stop]

    def frame_index(self, camera: str | None = None) -> np.ndarray:
        return self._index(camera or self.cameras[0], FRAME_INDEX)

    def _file(self, relative: str) -> Path:
        return self.path / relative

    def done_shards(self, camera: str, refresh: bool = False) -> frozenset[int]:
        """Shards of ``camera`` with a completion record (``book.done_shards``)."""
        return self.book.done_shards(camera, refresh)

    def completeness(self, camera: str | None = None) -> Completeness:
        """Shards and frames written, for one camera or summed over all."""
        return self.book.completeness(camera)

    @property
    def is_complete(self) -> bool:
        """Every shard written and the whole store published."""
        return self.num_frames == self.layout.num_frames and self.completeness().complete

    def _where(self, camera: str, shard: int) -> str:
        return f"store {self.path}: shard {shard} of {camera}"

    def open_shard_file(self, camera: str, shard: int, verify: bool) -> tuple[ShardFile, ShardRecord]:
        """Open a shard file and, with ``verify``, check the open file's bytes against its records.

        The file is hashed first, the records read after: a file is then accepted if it is the one a pending
        replacement announces, the one recorded, or the one the recorded file replaced (see docs/store-format.md).
        """
        where = self._where(camera, shard)
        try:
            shard_file = ShardFile.open(self._file(self.layout.shard_key(camera, shard)))
        except FileNotFoundError:
            raise StoreError(f"{where} is recorded but its file is gone") from None
        try:
            found = self._checksum(camera, shard, shard_file) if verify else None
            pending = self.book.pending_record(camera, shard)
            record = self.book.record(camera, shard)
            if record is None:
                raise MissingRowsError(f"{where} has no completion record")
            if record.store_id != self.provenance.store_id:
                raise StoreError(f"store {self.path} was replaced since it was opened; open it again")
            self._check_state(camera, record, where)
            if verify:
                accepted = record.versions + (pending.versions[:1] if pending else ())
                if found not in accepted:
                    raise StoreError(
                        f"{where} ({Path(self.layout.shard_key(camera, shard)).name}) fails its checksum: "
                        f"recorded {record.checksum} ({record.nbytes} bytes), found {found[0]} ({found[1]} bytes)"
                    )
        except BaseException:
            shard_file.close()
            raise
        return shard_file, record

    def _check_state(self, camera: str, record: ShardRecord, where: str) -> None:
        """Rows of an encoding with a state decode only with the state they were encoded with; a record naming none
        holds only rows of quarantined episodes (never served)."""
        encoding = self.layout.encoding
        if encoding.state_file is None:
            return
        if record.quantiser is None:
            episodes = set(self.episode_index(camera, record.start, record.stop).tolist())
            if not episodes <= {int(q["episode"]) for q in record.quarantined}:
                raise StoreError(f"{where} names no {encoding.state_name} but holds rows of episodes it does not "
                                 "quarantine")  # fmt: skip
        elif record.quantiser != self.book.encoding_state(camera).digest:
            raise StoreError(f"{where} was encoded with {encoding.state_name} {record.quantiser}, not the camera's "
                             f"({self.book.encoding_state(camera).digest}): its rows cannot be decoded")  # fmt: skip

    def _checksum(self, camera: str, shard: int, shard_file: ShardFile) -> tuple[str, int]:
        """(sha256, size) of an open shard file, hashed once per process for each version of the file."""
        stat = os.fstat(shard_file.fd)
        key = (camera, shard, stat.st_ino, stat.st_size, stat.st_mtime_ns)
        if key not in self._hashed:
            self._hashed[key] = checksum_fd(shard_file.fd)
        return self._hashed[key]

    def verify_shard(self, camera: str, shard: int) -> ShardRecord:
        """The shard's record; raises ``StoreError`` unless the shard's bytes match it (or its pending successor)."""
        shard_file, record = self.open_shard_file(camera, shard, verify=True)
        shard_file.close()
        return record

    def recorded_rows(self, camera: str, shard: int) -> tuple[ShardRecord, np.ndarray]:
        """A recorded shard's record and every row it records (published or not, quarantined rows as NaN), decoded
        from the very bytes checked against that record."""
        shard_file, record = self.open_shard_file(camera, shard, verify=True)
        try:
            rows = self._decode(camera, shard, shard_file.read_all())
        finally:
            shard_file.close()
        return record, rows[: record.stop - record.start]

    def _decode(self, camera: str, shard: int, data: bytes) -> np.ndarray:
        try:
            return self.codec(camera).decode(shard, data)
        except Exception as err:  # bytes no checksum vouched for (--no-verify-checksums): the codecs fail many ways
            raise StoreError(f"{self._where(camera, shard)} cannot be decoded ({type(err).__name__}: "
                             f"{' '.join(str(err).split())}); check it with featcache verify") from None  # fmt: skip

    def codec(self, camera: str) -> ShardCodec:
        if camera not in self._codecs:
            metadata = (self.path / self.layout.array_path(camera) / METADATA).read_bytes()
            self._codecs[camera] = ShardCodec(metadata, self.layout)
        return self._codecs[camera]

    def _shard(self, camera: str, shard: int) -> ShardFile:
        key = (camera, shard)
        shard_file = self._open.get_open(key)
        if shard_file is None:
            shard_file, record = self.open_shard_file(camera, shard, verify=self.verify_checksums)
            if self._direct_layout(camera):
                try:
                    shard_file.read_index(self.layout.frames_per_shard, self._where(camera, shard))
                except BaseException:
                    shard_file.close()
                    raise
            self._note_quarantined(camera, record)
            self._open.put(key, shard_file)
        return shard_file

    def _direct_layout(self, camera: str) -> bool:
        if camera not in self._direct:
            self._direct[camera] = direct_layout(self.features(camera), self.layout)
        return self._direct[camera]

    def _decoded_rows(self, camera: str, shard: int) -> np.ndarray:
        key = (camera, shard)
        if key not in self._decoded:
            self._decoded[key] = self._decode(camera, shard, self._shard(camera, shard).read_all())
            while len(self._decoded) > _DECODED_SHARDS:
                self._decoded.popitem(last=False)
        self._decoded.move_to_end(key)
        return self._decoded[key]

    def _note_quarantined(self, camera: str, record: ShardRecord) -> None:
        # The store's merged list already holds these; a shard's own record is a second, independent source.
        for entry in record.quarantined:
            self._left_out[camera].setdefault(int(entry["episode"]), entry["error"])

    def targets(
        self, camera: str, indices: Sequence[int] | np.ndarray, out: np.ndarray | None = None, encoded: bool = False
    ) -> np.ndarray:
        """Rows ``[k, *row_shape]`` (teacher targets ``[k, Np, D]``, or codes ``[k, 4]``) for global frame
        ``indices``; raises for any row not served.

        Served rows are those of the published state, in shards recorded complete, outside quarantined episodes.
        Rows of an encoding (``layout.encoding``: int8) are served decoded, as the kind's dtype; with ``encoded``, as
        stored (int8: ``[k, Np, D + 2]``, for the encoding's ``decode_torch`` with ``book.encoding_state(camera)``).
        ``out``: a C-contiguous array of the returned shape and dtype to fill (a reused or pinned buffer).
        """
        self._camera(camera)
        rows = np.asarray(indices, dtype=np.int64).reshape(-1)
        if rows.size and (rows.min() < 0 or rows.max() >= self.num_frames):
            bad = rows[(rows < 0) | (rows >= self.num_frames)]
            state = "published" if self.published else "published yet (the store has never been completed)"
            raise MissingRowsError(
                f"store {self.path}: frame indices beyond the {self.num_frames} {state}: {listed(bad.tolist())}"
            )
        per_shard = self.layout.frames_per_shard
        shards = np.unique(rows // per_shard)
        done = self.done_shards(camera)
        if not set(shards.tolist()) <= done:
            done = self.done_shards(camera, refresh=True)
        missing = [int(s) for s in shards if s not in done]
        if missing:
            missing_rows = rows[np.isin(rows // per_shard, missing)]
            raise MissingRowsError(
                f"store {self.path}: camera {camera}: rows not written: {listed(missing_rows.tolist())} "
                f"(shards {listed(missing)})"
            )
        for shard in shards.tolist():
            self._shard(camera, shard)  # opened (and verified) first: its record may name quarantined episodes
        self._refuse_quarantined(camera, rows)
        layout, encoding = self.layout, self.layout.encoding
        as_stored = encoded or encoding.stores_rows_as_served
        served = (len(rows), *(layout.stored_row_shape if as_stored else layout.row_shape))
        served_dtype = np.dtype(layout.stored_dtype if as_stored else layout.kind.dtype)
        if out is not None and (out.shape != served or out.dtype != served_dtype or not out.flags.c_contiguous):
            raise StoreError(f"out must be a C-contiguous {served_dtype} array of shape {served}")
        stored = out if as_stored and out is not None else np.empty((len(rows), *layout.stored_row_shape),
                                                                     dtype=layout.stored_dtype)  # fmt: skip
        direct = self._direct_layout(camera)
        for k, row in enumerate(rows.tolist()):
            shard, within = divmod(row, per_shard)
            if direct:
                self._shard(camera, shard).read_row(within, stored[k], self._where(camera, shard))
            else:
                stored[k] = self._decoded_rows(camera, shard)[within]
        if as_stored:
            return stored
        decoded = encoding.decode(stored, self.book.encoding_state(camera))
        nonfinite = ~np.isfinite(decoded.reshape(len(decoded), -1)).all(axis=1)
        if nonfinite.any():  # valid codes that decode to Inf: a scale or a state out of range, never served
            raise StoreError(f"store {self.path}: camera {camera}: frames {listed(rows[nonfinite].tolist())} decode to "
                             "non-finite rows; check the store with featcache verify")  # fmt: skip
        if out is None:
            return decoded
        out[...] = decoded
        return out

    def _refuse_quarantined(self, camera: str, rows: np.ndarray) -> None:
        left_out = self._left_out[camera]
        if not left_out:
            return
        hit = sorted(set(self.episode_index(camera)[rows].tolist()) & set(left_out))
        if hit:
            raise MissingRowsError(
                f"store {self.path}: camera {camera}: episode {hit[0]} is quarantined ({left_out[hit[0]]})"
                + (f"; also episodes {listed(hit[1:])}" if len(hit) > 1 else "")
            )

    def summary(self) -> dict[str, Any]:
        """Sizes and completeness, as ``featcache inspect`` prints them."""
        cameras = {}
        for camera in self.cameras:
            done = self.completeness(camera)
            records = self.book.complete_records(camera).values()
            cameras[camera] = {
                "frames_done": done.frames_done,
                "frames_total": done.frames_total,
                "shards_done": done.shards_done,
                "shards_total": done.shards_total,
                "bytes": sum(r.nbytes for r in records),
            }
        provenance = self.provenance.to_dict()
        return {
            "path": str(self.path),
            "array": self.layout.array,
            "complete": self.is_complete,
            "published": provenance["published"],
            "quarantine": provenance["quarantine"],
            "cameras": cameras,
        }

    def close(self) -> None:
        self._open.close_all()
        self._decoded.clear()

    def __del__(self) -> None:
        if hasattr(self, "_open"):
            self.close()

    def __repr__(self) -> str:
        done = self.completeness()
        return (
            f"FeatureStore({str(self.path)!r}, array={self.layout.array}, frames={self.num_frames}, "
            f"shards {done.shards_done}/{done.shards_total})"
        )


def open_store(path: str | Path, verify_checksums: bool = True, array: str = FEATURES) -> FeatureStore:
    """Open one array of a store for reading (``features`` where not told which: the public face keeps the default
    its callers outside featcache rely on; inside, every caller names the array). Each shard file is checked
    against its record's sha256 once per process, when first read, and again only if the file changed
    (``verify_checksums=False`` skips that, for trusted storage; docs/store-format.md gives its cost)."""
    return FeatureStore(path, verify_checksums=verify_checksums, array=array)
