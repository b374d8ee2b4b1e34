"""A store's life under its lock: create, resume, grow, rebuild beside it, record verification, publish, swap in.

Every function here that changes a store requires the store's lock (``StoreLock``), held by the calling process;
workers only ever write their own shards (``StoreWriter.write_shard``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import shutil
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from featcache.errors import DatasetChangedError, StoreError, StoreMismatchError
from featcache.options import VERIFY_LEVELS
from featcache.store.layout import lock_path, rebuild_path
from featcache.store.lock import StoreLock
from featcache.store.provenance import Provenance
from featcache.store.reader import FeatureStore, open_store
from featcache.store.records import TEMP_SUFFIX, fsync_path
from featcache.store.writer import PARTIAL_SUFFIX, StoreWriter, build_store, storage_error

__all__ = [
    "PreparedStore",
    "VERIFY_LEVELS",
    "clean_leftovers",
    "create_store",
    "open_existing_store",
    "prepare_store",
    "swap_in",
    "unverified_shards",
]

STAGING_SUFFIX = ".creating"


def _require_lock(path: Path) -> None:
    if not StoreLock.held(path):
        raise StoreError(f"store {path}: writers must hold its lock ({lock_path(path)}); take it with StoreLock")


def open_existing_store(path: str | Path) -> FeatureStore | None:
    """The store at ``path``; ``None`` where nothing is there; an error where something else is."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        return open_store(path)
    except StoreError as err:
        raise StoreMismatchError(f"{path} exists and is not a featcache store ({err}); choose another --out") from None


def clean_leftovers(path: str | Path) -> int:
    """Remove what a killed writer left: temporary files in the store, half-built stores beside it; finish or undo
    an interrupted shard replacement. Only under the lock, so no live writer's files are touched."""
    path = Path(path)
    _require_lock(path)
    leftovers = [*path.rglob(f"*{TEMP_SUFFIX}"), *path.rglob(f"*{PARTIAL_SUFFIX}")] if path.is_dir() else []
    for leftover in leftovers:
        leftover.unlink(missing_ok=True)
    stagings = list(path.parent.glob(f".{path.name}.*{STAGING_SUFFIX}"))
    for staging in stagings:
        shutil.rmtree(staging, ignore_errors=True)
    if (path / "zarr.json").is_file() and open_existing_store(path).provenance.format_version >= 2:
        StoreWriter(path).recover()
    return len(leftovers) + len(stagings)


def create_store(
    path: str | Path, provenance: Provenance, episode_index: np.ndarray, frame_index: np.ndarray
) -> StoreWriter:
    """Create a store atomically: built beside ``path``, then renamed into place. Takes the lock itself."""
    path = Path(path)
    with StoreLock(path):
        if path.exists():
            raise StoreError(f"{path} already exists")
        staging = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}{STAGING_SUFFIX}")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            build_store(staging, provenance, episode_index, frame_index)
            os.rename(staging, path)
            fsync_path(path.parent)
        except OSError as err:
            shutil.rmtree(staging, ignore_errors=True)
            raise storage_error("create store", path, err) from err
        return StoreWriter(path)


@dataclass
class PreparedStore:
    writer: StoreWriter
    path: Path  # where shards go: the store itself, or the replacement built beside it
    final: Path  # the store readers open
    grew_from_frames: int | None = None

    @property
    def replacing(self) -> bool:
        return self.path != self.final


def _check_dataset(store: FeatureStore, wanted: Provenance, fingerprint_of: Callable[[int], str], fix: str) -> None:
    known = store.provenance.dataset.num_episodes
    if wanted.dataset.num_episodes < known or fingerprint_of(known) != store.provenance.dataset.fingerprint:
        now = fingerprint_of(min(known, wanted.dataset.num_episodes))
        raise DatasetChangedError(
            f"dataset {wanted.dataset.root}: its first {known} episodes are no longer those store {store.path} was "
            f"made from (fingerprint {store.provenance.dataset.fingerprint[:19]}…, now {now[:19]}…); {fix}"
        )


def _resumable_rebuild(target: Path, wanted: Provenance, fingerprint_of: Callable[[int], str]) -> FeatureStore | None:
    """A replacement left by a rebuild that was cut short, if it is one for ``wanted``; anything else there goes."""
    try:
        staged = open_existing_store(target)
        if staged is not None and not staged.provenance.identity_differences(wanted):
            _check_dataset(staged, wanted, fingerprint_of, "")
            return staged
    except StoreError:
        pass
    shutil.rmtree(target, ignore_errors=True)
    return None


def prepare_store(
    path: str | Path,
    wanted: Provenance,
    frame_indices: tuple[np.ndarray, np.ndarray],
    fingerprint_of: Callable[[int], str],
    rebuild: bool = False,
) -> PreparedStore:
    """Create, resume or grow the store at ``path`` for ``wanted``; with ``rebuild``, the same for a replacement
    beside it (resumed if a rebuild was cut short), which ``swap_in`` puts in place once it is complete.

    A store made with other settings is refused naming each field; so is a dataset whose first episodes changed.
    """
    path = Path(path)
    _require_lock(path)
    existing = open_existing_store(path)
    target = rebuild_path(path) if rebuild and existing is not None else path
    if target != path:
        existing = _resumable_rebuild(target, wanted, fingerprint_of)
    elif existing is not None:
        differences = existing.provenance.identity_differences(wanted)
        if differences:
            raise StoreMismatchError(
                f"store {path} was made with other settings ({'; '.join(differences)}); "
                "replace it with --overwrite (featcache extract) or --rebuild (featcache run), or choose another --out"
            )
        # A replacement being resumed was checked by _resumable_rebuild already.
        _check_dataset(existing, wanted, fingerprint_of, "recompute the store with --overwrite (featcache extract) or "
                       "--rebuild (featcache run)")  # fmt: skip
    if existing is None:
        return PreparedStore(create_store(target, wanted, *frame_indices), target, path)
    clean_leftovers(target)
    writer = StoreWriter(target)
    prepared = PreparedStore(writer, target, path)
    if wanted.dataset.num_episodes > existing.provenance.dataset.num_episodes:
        prepared.grew_from_frames = writer.layout.num_frames
        writer.grow(wanted, *frame_indices)
    elif (existing.provenance.dataset.root, existing.provenance.dataset.repo_id) != (
        wanted.dataset.root, wanted.dataset.repo_id
    ):
        writer.set_dataset(wanted.dataset)
    return prepared


def unverified_shards(store: FeatureStore, level: str) -> dict[str, list[int]]:
    """Recorded shards, per camera, with no verification record of their current bytes at ``level`` or above."""
    wanted = VERIFY_LEVELS.index(level)
    unverified = {}
    for camera in store.cameras:
        shards = []
        for shard in sorted(store.complete_records(camera)):
            verified = store.verified(camera, shard)
            if verified is None or VERIFY_LEVELS.index(verified.level) < wanted:
                shards.append(shard)
        unverified[camera] = shards
    return unverified


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False where the system cannot."""
    libc_name = ctypes.util.find_library("c")
    if libc_name is None:
        return False
    libc = ctypes.CDLL(libc_name, use_errno=True)
    if not hasattr(libc, "renameat2"):
        return False
    if libc.renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise storage_error("swap in", b, OSError(code, os.strerror(code)))


def swap_in(built: str | Path, path: str | Path) -> None:
    """Put a complete replacement in place of the store at ``path``, then delete the old store.

    One atomic exchange where the filesystem offers it: a reader opening ``path`` finds the old store or the new one,
    never neither. Elsewhere, two renames, with a moment between them when ``path`` is absent.
    """
    built, path = Path(built), Path(path)
    _require_lock(path)
    if _exchange(built, path):
        old = built
    else:
        old = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.old")
        os.rename(path, old)
        os.rename(built, path)
    fsync_path(path.parent)
    shutil.rmtree(old, ignore_errors=True)
