"""The bookkeeping of one array of a store, shared by its reader and its writer: which shards are recorded
(completion, pending and verification records), how complete the array is, and each camera's encoding state.

Reads the record files only; the writer (``featcache.store.writer``) writes them, each last, after what it announces
is durable.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from featcache.encodings import EncodingState
from featcache.errors import StoreError
from featcache.store.layout import FORMAT_VERSION, StoreLayout
from featcache.store.records import VERIFY_LEVELS, ShardRecord, VerifiedRecord, read_record, read_verified, still_holds

__all__ = ["Completeness", "ShardBook"]


@dataclass(frozen=True)
class Completeness:
    shards_done: int
    shards_total: int
    frames_done: int
    frames_total: int

    @property
    def complete(self) -> bool:
        return self.shards_done == self.shards_total


class ShardBook:
    """The records of one array of the store at ``path``, laid out as ``layout``, of format ``format_version``.

    Owns: the shards known recorded per camera (refreshed on demand) and the encoding states read."""

    def __init__(self, path: str | Path, layout: StoreLayout, format_version: int = FORMAT_VERSION) -> None:
        self.path, self.layout, self.format_version = Path(path), layout, format_version
        self._done: dict[str, set[int]] = {}
        self._states: dict[str, EncodingState] = {}

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.layout.cameras

    def check_camera(self, camera: str) -> str:
        if camera not in self.layout.cameras:
            raise StoreError(f"store {self.path} has no camera {camera!r}; it has {', '.join(self.layout.cameras)}")
        return camera

    def _file(self, relative: str) -> Path:
        return self.path / relative

    def done_shards(self, camera: str, refresh: bool = False) -> frozenset[int]:
        """Shards of ``camera`` with a completion record."""
        if refresh or camera not in self._done:
            folder = self._file(self.layout.records_dir(self.check_camera(camera), self.format_version))
            names = [p.name.removesuffix(".json") for p in folder.glob("*.json")] if folder.is_dir() else []
            self._done[camera] = {int(n) for n in names if n.isdigit()}
        return frozenset(self._done[camera])

    def record(self, camera: str, shard: int) -> ShardRecord | None:
        return read_record(self._file(self.layout.record_path(camera, shard, self.format_version)))

    def pending_record(self, camera: str, shard: int) -> ShardRecord | None:
        """The record of a file that is replacing the shard's recorded one, while the replacement is under way."""
        if self.format_version == 1:
            return None
        return read_record(self._file(self.layout.pending_record_path(camera, shard)))

    def verified(self, camera: str, shard: int) -> VerifiedRecord | None:
        """The shard's verification record, if it is of the bytes recorded now."""
        if self.format_version == 1:
            return None
        found = read_verified(self._file(self.layout.verified_path(camera, shard)))
        record = self.record(camera, shard)
        return found if found is not None and record is not None and found.checksum == record.checksum else None

    def records(self, camera: str) -> dict[int, ShardRecord]:
        """Every shard record of ``camera``, read from disk now."""
        found = ((shard, self.record(camera, shard)) for shard in self.done_shards(camera, refresh=True))
        return {shard: record for shard, record in found if record is not None}

    def complete_records(self, camera: str) -> dict[int, ShardRecord]:
        """Records of shards written whole for the current layout; a shard written before the store grew is not."""
        return {
            shard: record
            for shard, record in self.records(camera).items()
            if shard < self.layout.num_shards and (record.start, record.stop) == self.layout.shard_range(shard)
        }

    def layout_complete(self) -> bool:
        return all(len(self.complete_records(c)) == self.layout.num_shards for c in self.cameras)

    def completeness(self, camera: str | None = None) -> Completeness:
        """Shards and frames written, for one camera or summed over all."""
        cameras = [camera] if camera else list(self.cameras)
        shards_done = frames_done = 0
        for name in cameras:
            done = self.complete_records(name)
            shards_done += len(done)
            frames_done += sum(record.stop - record.start for record in done.values())
        return Completeness(
            shards_done=shards_done,
            shards_total=self.layout.num_shards * len(cameras),
            frames_done=int(frames_done),
            frames_total=self.layout.num_frames * len(cameras),
        )

    def unverified(self, level: str) -> dict[str, list[int]]:
        """Recorded shards, per camera, with no verification record of their current bytes at ``level`` or above.

        A verification record holds only while the shard's file still holds the verified bytes: a file whose size is
        not its record's, or that changed after it was verified, is re-hashed, and counts as unverified if it
        differs."""
        wanted = VERIFY_LEVELS.index(level)
        unverified = {}
        for camera in self.cameras:
            shards = []
            for shard, record in sorted(self.complete_records(camera).items()):
                verified = self.verified(camera, shard)
                if verified is None or VERIFY_LEVELS.index(verified.level) < wanted or not self._still_verified(
                    camera, shard, record
                ):
                    shards.append(shard)
            unverified[camera] = shards
        return unverified

    def _still_verified(self, camera: str, shard: int, record: ShardRecord) -> bool:
        shard_file = self._file(self.layout.shard_key(camera, shard))
        verified = self._file(self.layout.verified_path(camera, shard))
        return still_holds(shard_file, ((record.checksum, record.nbytes),), verified)

    def state_fixed(self, camera: str) -> bool:
        """Whether the camera's encoding state file is there (an encoding with one: int8's quantiser)."""
        return self._file(self.layout.state_path(camera)).exists()

    def encoding_state(self, camera: str) -> EncodingState | None:
        """The state the camera's rows are encoded with (int8: its quantiser), for ``layout.encoding``'s ``decode``
        or ``decode_torch``; None for an encoding without one."""
        encoding = self.layout.encoding
        if encoding.state_file is None:
            return None
        if camera not in self._states:
            path = self._file(self.layout.state_path(camera))
            try:
                self._states[camera] = encoding.read_state(json.loads(path.read_text()), str(path), self.layout.row_shape)
            except FileNotFoundError:
                raise StoreError(f"store {self.path}: camera {camera} has no {encoding.state_name} ({path} is "
                                 "missing)") from None  # fmt: skip
            except (OSError, ValueError) as err:
                raise StoreError(f"store {self.path}: cannot read {path}: {err}") from None
        return self._states[camera]
