"""Writing to a store: whole shards, each made durable before the record that announces it.

A shard that already has a record (it grew, or it is recomputed) is replaced in three durable steps: a pending
record naming the new file's checksum, the file renamed into place, then the record (which names the file it
replaced). A reader hashing its open file between any two steps finds it accepted by one of them
(``FeatureStore.open_shard_file``); ``recover`` finishes or undoes a replacement cut short by a crash.
"""

from __future__ import annotations

import os
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import zarr
import zarr.codecs

from featcache.errors import NonFiniteTargetsError, StoreError
from featcache.fsutil import checksum_file, fsync_path, now, write_json_atomic
from featcache.encodings import EncodingState
from featcache.store.layout import (
    EPISODE_INDEX,
    FRAME_INDEX,
    INDEX_CHUNK,
    METADATA,
    PARTIAL_SUFFIX,
    PENDING_SUFFIX,
    PROVENANCE_ATTR,
    TEMP_SUFFIX,
    StoreLayout,
    private_name,
    write_probe_name,
)
from featcache.store.provenance import (
    DatasetState,
    Provenance,
    Published,
    QuarantineEntry,
    merge_quarantine,
    store_attribute,
)
from featcache.store.book import ShardBook
from featcache.store.reader import FeatureStore, read_provenance
from featcache.store.records import ShardRecord, VerifiedRecord, still_holds

__all__ = ["StoreWriter", "add_array", "build_store", "storage_error", "write_store_attribute"]


def storage_error(action: str, path: Path, err: OSError) -> StoreError:
    return StoreError(f"cannot {action} {path}: {err.strerror or err}")


def _local(path: Path) -> zarr.storage.LocalStore:
    return zarr.storage.LocalStore(path)


def _lay_out(root: zarr.Group, layout: StoreLayout, episode_index: np.ndarray, frame_index: np.ndarray) -> None:
    """Create ``layout``'s array for each camera (replacing one a killed writer left without provenance), and the
    cameras' frame index arrays where they are missing or shorter: other arrays' rows keep theirs."""
    if len(episode_index) != layout.num_frames or len(frame_index) != len(episode_index):
        raise StoreError("episode_index and frame_index must have one entry per frame")
    for camera in layout.cameras:
        group = root.require_group(camera)
        group.create_array(
            layout.array,
            shape=(layout.num_frames, *layout.stored_row_shape),
            chunks=(1, *layout.stored_row_shape),
            shards=(layout.frames_per_shard, *layout.stored_row_shape),
            dtype=layout.stored_dtype,
            fill_value=layout.encoding.fill_value,
            compressors=layout.kind.compressors(layout.compressor, layout.dtype),
            dimension_names=layout.kind.dimension_names,
            overwrite=True,
        )
        _extend_index(group, episode_index, frame_index)


def _extend_index(group: zarr.Group, episode_index: np.ndarray, frame_index: np.ndarray) -> None:
    """The camera's ``episode_index`` and ``frame_index`` at least as long as these; entries there stay (a store's
    arrays are of one dataset, checked by fingerprint, so those entries are the same)."""
    new = len(episode_index)
    for name, values in ((EPISODE_INDEX, episode_index), (FRAME_INDEX, frame_index)):
        if name not in group:
            group.create_array(
                name, shape=(new,), chunks=(INDEX_CHUNK,), dtype="int64", fill_value=-1, dimension_names=("frame",)
            )[:] = values
            continue
        array = group[name]
        old = array.shape[0]
        if new > old:
            array.resize((new,))
            array[old:new] = values[old:new]


def build_store(path: Path, provenance: Provenance, episode_index: np.ndarray, frame_index: np.ndarray) -> None:
    """Lay out a new store holding one array at ``path`` (a fresh folder), its provenance last: a folder without it
    is not a store. ``featcache.store.lifecycle.create_store`` builds beside the final name and renames."""
    root = zarr.open_group(_local(path), mode="w", zarr_format=3)
    _lay_out(root, provenance.layout, episode_index, frame_index)
    root.attrs[PROVENANCE_ATTR] = store_attribute({provenance.layout.array: replace(provenance, store_id=uuid.uuid4().hex)})


def write_store_attribute(path: Path, arrays: dict[str, Provenance]) -> None:
    """Make the root attribute of the store at ``path`` the provenance of ``arrays``, durably (zarr replaces
    ``zarr.json`` by rename; it is then flushed). Callers turn an ``OSError`` into their own ``StoreError``."""
    zarr.open_group(_local(path), mode="r+").attrs[PROVENANCE_ATTR] = store_attribute(arrays)
    fsync_path(path / METADATA)


def add_array(path: Path, provenance: Provenance, episode_index: np.ndarray, frame_index: np.ndarray) -> None:
    """Add ``provenance``'s array to an existing store (under its lock), its provenance last: the arrays already
    there are not touched; an add cut short leaves an array no provenance names, laid out afresh by the next."""
    name = provenance.layout.array
    _, arrays = read_provenance(path)
    if name in arrays:
        raise StoreError(f"store {path} already holds a {name} array")
    try:
        _lay_out(zarr.open_group(_local(path), mode="r+"), provenance.layout, episode_index, frame_index)
        write_store_attribute(path, arrays | {name: replace(provenance, store_id=uuid.uuid4().hex)})
    except OSError as err:
        raise storage_error(f"add the {name} array to", path, err) from err


def _replace_into_place(temp: Path, path: Path) -> None:
    os.replace(temp, path)
    fsync_path(path.parent)


class StoreWriter:
    """Writes to an existing store. Every change is durable before the record or attribute that announces it.

    Workers write their own shards with it; everything else (growth, quarantine, publication) runs in the process
    holding the store's lock (``featcache.store.lifecycle``).

    Owns: its array's ``book`` (the records it writes) and a reader of the rows it carries over, verified.
    """

    def __init__(self, path: str | Path, array: str) -> None:
        self.path = Path(path)
        self.array = array
        self._open()
        # Version 2 differs from 3 only in its root attribute, which the first change rewrites; version 1 kept
        # its records elsewhere.
        if self.provenance.format_version < 2:
            raise StoreError(
                f"store {self.path} has format version {self.provenance.format_version}: readable, but this "
                "featcache writes only the current version; rebuild it (--overwrite, or featcache run --rebuild)"
            )
        self._probe_writable()

    def _open(self) -> None:
        # The lock holder opened the store and checked its metadata and indices (``prepare_store``); a writer, one
        # per shard task, does not read them all again: it reads the rows it needs.
        self._reader = FeatureStore(self.path, verify_checksums=True, array=self.array, check_metadata=False)
        self.book = ShardBook(self.path, self.layout, self.provenance.format_version)

    @property
    def layout(self) -> StoreLayout:
        return self._reader.layout

    @property
    def provenance(self) -> Provenance:
        return self._reader.provenance

    def _probe_writable(self) -> None:
        # os.access says yes to root on a read-only filesystem; only a write tells.
        probe = self.path / write_probe_name()
        try:
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as err:
            raise StoreError(f"store {self.path} is not writable: {err.strerror or err}") from err

    def _set_provenance(self, provenance: Provenance) -> None:
        """Replace this array's provenance; every other array's stays as it is on disk."""
        _, arrays = read_provenance(self.path)
        try:
            write_store_attribute(self.path, arrays | {self.array: provenance})
        except OSError as err:
            raise storage_error("update the provenance of", self.path, err) from err
        self._open()

    def recorded_rows(self, camera: str, shard: int, stop: int) -> np.ndarray:
        """Rows of a recorded shard up to global frame ``stop``, from its file checked against its record: what a
        grown shard carries over is never bytes that nobody verified."""
        record, rows = self._reader.recorded_rows(camera, shard)
        if record.stop < stop:
            raise StoreError(f"store {self.path}: shard {shard} of {camera} has no record covering rows up to {stop}")
        return rows[: stop - record.start]

    def encode(self, camera: str, rows: np.ndarray) -> np.ndarray:
        """Rows ``[n, *row_shape]`` as the shard files store them (``layout.encoding``), with the camera's encoding
        state, which the first valid rows written fix where the camera has none yet. Non-finite rows (quarantined
        episodes) become the fill value."""
        encoding = self.layout.encoding
        if self.awaits_first_shard(camera):
            fitted = encoding.fit(rows)
            if fitted is None:  # no valid row yet: every row is the fill value
                return encoding.encode(rows, None)
            self._fix_state(camera, fitted)
        return encoding.encode(rows, self.book.encoding_state(camera))

    def awaits_first_shard(self, camera: str) -> bool:
        """Whether the camera's encoding state is still to be fixed by the first valid rows written: until it is,
        the camera's shards are written one at a time (``RowEncoding.needs_first_shard``)."""
        return self.layout.encoding.needs_first_shard and not self.book.state_fixed(camera)

    def _fix_state(self, camera: str, fitted: EncodingState) -> None:
        path = self.path / self.layout.state_path(camera)
        temp = path.with_name(private_name(path.name, TEMP_SUFFIX))
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(temp, "w") as f:
                f.write(fitted.to_json())
                f.flush()
                os.fsync(f.fileno())
            try:
                os.link(temp, path)  # never replaces the one another task fixed first: every shard uses that
            except FileExistsError:
                pass
            fsync_path(path.parent)
        except OSError as err:
            raise storage_error(f"write the {self.layout.encoding.state_name} of {camera} in", self.path, err) from err
        finally:
            temp.unlink(missing_ok=True)

    def _state_digest(self, camera: str, rows: np.ndarray) -> str | None:
        """What a shard's record names: the camera's encoding state; none for an encoding without one, or for a
        shard of fill rows alone (every episode in it quarantined) written before any valid row fixed it."""
        encoding = self.layout.encoding
        if encoding.state_file is None:
            return None
        if not self.awaits_first_shard(camera):
            return self.book.encoding_state(camera).digest
        if not encoding.invalid_rows(rows).all():
            raise StoreError(f"store {self.path}: camera {camera}: rows encoded without the camera's "
                             f"{encoding.state_name}")  # fmt: skip
        return None

    def write_shard(
        self, camera: str, shard: int, features: np.ndarray, quarantined: list[dict] = (),
        sources: dict[str, list] | None = None,
    ) -> ShardRecord:
        """Write a shard's rows ``[frames, *stored_row_shape]`` (``encode``), make them durable, then record the
        shard complete.

        ``quarantined``: ``{"episode", "error"}`` of episodes whose rows here are left unwritten (fill) on purpose.
        ``sources``: the dataset files the rows were decoded from (``ShardRecord.sources``).
        Every other row must be valid for the array's kind (finite features, written codes): a shard holding an
        invalid one is refused, naming its frames, and nothing of it is written.
        """
        if camera not in self.layout.cameras:
            raise StoreError(f"store {self.path} has no camera {camera!r}")
        start, stop = self.layout.shard_range(shard)
        expected = (stop - start, *self.layout.stored_row_shape)
        if features.shape != expected:
            raise StoreError(f"shard {shard} of {camera}: {self.array} shape {features.shape}, expected {expected}")
        self._refuse_invalid_rows(camera, start, features, quarantined)
        shard_file = self.path / self.layout.shard_key(camera, shard)
        temp = shard_file.with_name(private_name(shard_file.name, PARTIAL_SUFFIX))
        data = self._reader.codec(camera).encode(shard, features)
        previous = self.book.record(camera, shard)
        try:
            shard_file.parent.mkdir(parents=True, exist_ok=True)
            with open(temp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            checksum, nbytes = checksum_file(temp)  # read back: the record vouches for what is on disk
            record = ShardRecord(
                camera, shard, start, stop, nbytes, checksum, now(), list(quarantined),
                replaces={"checksum": previous.checksum, "nbytes": previous.nbytes} if previous else None,
                store_id=self.provenance.store_id, sources=dict(sources or {}),
                quantiser=self._state_digest(camera, features),
            )  # fmt: skip
            pending = self.path / self.layout.pending_record_path(camera, shard)
            if previous is not None:
                write_json_atomic(pending, record.to_dict())
            _replace_into_place(temp, shard_file)
        except OSError as err:
            temp.unlink(missing_ok=True)
            raise storage_error(f"write shard {shard} of {camera} in", self.path, err) from err
        write_json_atomic(self.path / self.layout.record_path(camera, shard), record.to_dict())
        pending.unlink(missing_ok=True)
        return record

    def _refuse_invalid_rows(self, camera: str, start: int, rows: np.ndarray, quarantined: list[dict]) -> None:
        encoding = self.layout.encoding
        invalid = encoding.invalid_rows(rows)
        if not invalid.any():
            return
        episodes = self._reader.episode_index(camera, start, start + len(rows))
        invalid &= ~np.isin(episodes, [int(q["episode"]) for q in quarantined])
        if invalid.any():
            frames = (start + np.flatnonzero(invalid)).tolist()
            raise NonFiniteTargetsError(
                f"store {self.path}: the {self.array} rows of {camera} at frames {frames[:8]}"
                f"{' …' if len(frames) > 8 else ''} hold {encoding.invalid}; the shard was not written"
            )

    def recover(self) -> None:
        """Finish each replacement a crash cut short (its file in place: write its record), or undo it (the old file
        still in place: drop the pending record). Run under the store's lock, before anything else writes."""
        for camera in self.layout.cameras:
            folder = self.path / self.layout.records_dir(camera)
            for pending_path in folder.glob(f"*{PENDING_SUFFIX}") if folder.is_dir() else ():
                shard = int(pending_path.name.split(".")[0])
                pending = self.book.pending_record(camera, shard)
                shard_file = self.path / self.layout.shard_key(camera, shard)
                if pending is not None and shard_file.exists() and checksum_file(shard_file) == (
                    pending.checksum, pending.nbytes
                ):
                    write_json_atomic(self.path / self.layout.record_path(camera, shard), pending.to_dict())
                pending_path.unlink()

    def forget_damaged(self) -> dict[str, list[int]]:
        """Forget (``invalidate``) every recorded shard whose file is gone or no longer holds the recorded bytes, so
        that the run recomputes it; returns them per camera. Cheap: a file is re-hashed only where its size differs
        from its record's or it was modified after its record was written (a shard is renamed into place before
        its record is written, and never written in place)."""
        damaged: dict[str, list[int]] = {}
        for camera in self.layout.cameras:
            for shard, record in sorted(self.book.records(camera).items()):
                shard_file = self.path / self.layout.shard_key(camera, shard)
                if not still_holds(shard_file, record.versions, self.path / self.layout.record_path(camera, shard)):
                    damaged.setdefault(camera, []).append(shard)
        for camera, shards in damaged.items():
            for shard in shards:
                self.invalidate(camera, shard)
        return damaged

    def invalidate(self, camera: str, shard: int) -> None:
        """Forget a shard whose bytes failed verification: readers stop serving it, the next run recomputes it."""
        for relative in (self.layout.record_path(camera, shard), self.layout.verified_path(camera, shard)):
            (self.path / relative).unlink(missing_ok=True)
        fsync_path(self.path / self.layout.records_dir(camera))

    def mark_verified(self, record: ShardRecord, level: str) -> None:
        verified = VerifiedRecord(record.camera, record.shard, record.checksum, level, now())
        write_json_atomic(self.path / self.layout.verified_path(record.camera, record.shard), verified.to_dict())

    def grow(self, provenance: Provenance, episode_index: np.ndarray, frame_index: np.ndarray) -> None:
        """Extend this array (and the frame indices, where shorter) to ``provenance``'s frame count; rows already
        there stay as they are, and so does every other array. What readers are served (``published``) and the
        quarantine are carried over."""
        old, new = self.layout.num_frames, provenance.layout.num_frames
        if new < old:
            raise StoreError(f"store {self.path} cannot shrink from {old} to {new} frames")
        try:
            for camera in self.layout.cameras:
                group = zarr.open_group(_local(self.path), path=camera, mode="r+")
                rows = group[self.array]
                rows.resize((new, *rows.shape[1:]))
                _extend_index(group, episode_index, frame_index)
        except OSError as err:
            raise storage_error("grow", self.path, err) from err
        # The layout is announced last: a run killed before this line simply grows the store again.
        current = self.provenance
        self._set_provenance(
            replace(
                provenance,
                store_id=current.store_id,
                created_at=current.created_at,
                published=current.published,
                quarantine=current.quarantine,
                dataset=current.dataset.grown_to(provenance.dataset),
            )
        )

    def set_dataset(self, dataset: DatasetState) -> None:
        """Record where the same dataset is now (a renamed folder, another repo id): its content is unchanged."""
        self._set_provenance(replace(self.provenance, dataset=replace(dataset, history=self.provenance.dataset.history)))

    def add_quarantine(self, entries: list[QuarantineEntry] | tuple[QuarantineEntry, ...]) -> tuple[QuarantineEntry, ...]:
        """Merge newly quarantined episodes into the store's list; entries already there are kept."""
        merged = merge_quarantine(self.provenance.quarantine, entries)
        if merged != self.provenance.quarantine:
            self._set_provenance(replace(self.provenance, quarantine=merged))
        return merged

    def publish(self) -> Published:
        """Let readers see the store as it is now. Callers publish only a complete, verified store."""
        if not self.book.layout_complete():
            raise StoreError(f"store {self.path} is not complete; it cannot be published")
        dataset = self.provenance.dataset
        checks = {camera: self._reader.index_digests(camera, self.layout.num_frames) for camera in self.layout.cameras}
        published = Published(self.layout.num_frames, dataset.num_episodes, dataset.fingerprint, now(), checks)
        self._set_provenance(replace(self.provenance, published=published))
        return published
