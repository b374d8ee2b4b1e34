"""Shard records: a completion record is written last, after the shard's bytes are durable, and is the only proof a
shard is done; a verification record says those same bytes passed verification."""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

from featcache.fsutil import checksum_file

__all__ = [
    "MAX_RECOMPUTE_FRAMES",
    "VERIFY_LEVELS",
    "ShardRecord",
    "VerifiedRecord",
    "read_record",
    "read_verified",
    "still_holds",
]

# What a verification record vouches for, weakest first: nothing; the bytes against the shard's record and every row
# valid; also some rows recomputed with the teacher.
VERIFY_LEVELS = ("none", "checksums", "recompute")
# The most frames one verification recomputes: each is a teacher forward pass made while the store's lock is held.
MAX_RECOMPUTE_FRAMES = 100_000
log = logging.getLogger("featcache")


@dataclass(frozen=True)
class ShardRecord:
    camera: str
    shard: int
    start: int
    stop: int
    nbytes: int
    checksum: str
    written_at: str
    # Episodes whose rows were left unwritten on purpose (--on-error skip-episode): {"episode": N, "error": "…"}.
    quarantined: list[dict] = field(default_factory=list)
    # The recorded file this one replaced ({"checksum", "nbytes"}): a reader that opened that file before the
    # replacement may still verify and read it, since it holds the same published rows.
    replaces: dict | None = None
    store_id: str | None = None
    # What the rows were decoded from, as it was just before (``featcache.sources.content``): {a dataset file, or
    # one column of one: [size, mtime_ns, sha256]} (empty in stores written before content was recorded).
    sources: dict[str, list] = field(default_factory=dict)
    # Rows of an encoding with a state (int8's quantiser): the digest of the camera's state they were encoded with.
    quantiser: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def versions(self) -> tuple[tuple[str, int], ...]:
        """(checksum, size) of the files this record vouches for: its own, and the one it replaced."""
        mine = ((self.checksum, self.nbytes),)
        return mine + ((self.replaces["checksum"], self.replaces["nbytes"]),) if self.replaces else mine


@dataclass(frozen=True)
class VerifiedRecord:
    camera: str
    shard: int
    checksum: str  # the completion record's checksum when the shard was verified
    level: str  # "checksums" or "recompute"
    verified_at: str

    def to_dict(self) -> dict:
        return asdict(self)


def _read(kind: type, path: Path):
    try:
        return kind(**json.loads(path.read_text()))
    except FileNotFoundError:
        return None
    except (json.JSONDecodeError, TypeError, UnicodeDecodeError):
        # Unreadable is unrecorded: the shard is never served, and the next run recomputes it. Said, not silent.
        log.warning("record %s is damaged: its shard counts as not written (the next run recomputes it)", path)
        return None


def still_holds(path: Path, accepted: tuple[tuple[str, int], ...], since: Path) -> bool:
    """Whether the file at ``path`` holds one of the ``accepted`` (checksum, size) versions, the first its own record's.
    Trusted without reading while its size is that first one's and it has not changed since ``since`` (a record, a
    verification record) was written: a shard is renamed into place before any record of it is written, and never
    written in place. Re-hashed otherwise; False where either file is gone."""
    try:
        found, reference = path.stat(), since.stat()
    except FileNotFoundError:
        return False
    if found.st_size == accepted[0][1] and found.st_mtime_ns <= reference.st_mtime_ns:
        return True
    return checksum_file(path) in accepted


def read_record(path: Path) -> ShardRecord | None:
    """The record at ``path``, or ``None`` where there is none (or only an unreadable one)."""
    return _read(ShardRecord, path)


def read_verified(path: Path) -> VerifiedRecord | None:
    return _read(VerifiedRecord, path)
