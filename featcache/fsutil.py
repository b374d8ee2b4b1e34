"""File helpers every part of featcache shares: content digests, durable writes, timestamps. Nothing here knows the
store's layout; the store, the sources' content check and glad-train's checkpoints all build on these."""

from __future__ import annotations

import hashlib
import json
import os
import threading
from datetime import UTC, datetime
from pathlib import Path

from featcache.errors import StoreError

__all__ = ["CHECKSUM_ALGORITHM", "TEMP_SUFFIX", "checksum_fd", "checksum_file", "fsync_path", "now", "write_json_atomic"]

CHECKSUM_ALGORITHM = "sha256"
TEMP_SUFFIX = ".tmp"


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def checksum_file(path: Path) -> tuple[str, int]:
    """(``sha256:<hex>``, size in bytes) of a file."""
    with open(path, "rb") as f:
        digest = hashlib.file_digest(f, CHECKSUM_ALGORITHM)
        size = f.tell()
    return f"{CHECKSUM_ALGORITHM}:{digest.hexdigest()}", size


def checksum_fd(fd: int) -> tuple[str, int]:
    """(``sha256:<hex>``, size) of the file open at ``fd``, read from its start; ``fd`` stays open."""
    with open(os.dup(fd), "rb") as f:
        f.seek(0)
        digest = hashlib.file_digest(f, CHECKSUM_ALGORITHM)
        size = f.tell()
    return f"{CHECKSUM_ALGORITHM}:{digest.hexdigest()}", size


def fsync_path(path: Path) -> None:
    """Flush a file's or a directory's contents to stable storage."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json_atomic(path: Path, data: dict) -> None:
    """Write, flush, rename into place, flush the directory: the file is there whole or not at all."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temp = path.with_name(path.name + f".{os.getpid()}-{threading.get_ident()}{TEMP_SUFFIX}")
    try:
        with open(temp, "w") as f:
            json.dump(data, f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(temp, path)
    except OSError as err:
        temp.unlink(missing_ok=True)
        raise StoreError(f"cannot write {path}: {err.strerror or err}") from err
    fsync_path(path.parent)
