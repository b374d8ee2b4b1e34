"""A store's life under its lock: create, resume, grow, rebuild beside it, record verification, publish, swap in.

Every function here that changes a store requires the store's lock (``StoreLock``), held by the calling process;
workers only ever write their own shards (``StoreWriter.write_shard``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import json
import logging
import os
import shutil
import uuid
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from featcache.arrays import FEATURES
from featcache.errors import DamagedStoreError, DatasetChangedError, MissingArrayError, StoreError, StoreMismatchError
from featcache.store.layout import (
    EPISODE_INDEX,
    FORMAT_NAME,
    FRAME_INDEX,
    METADATA,
    OLD_SUFFIX,
    PARTIAL_SUFFIX,
    RECORDS,
    STAGING_SUFFIX,
    TEMP_SUFFIX,
    lock_path,
    old_path,
    rebuild_path,
    staging_path,
    swap_marker_path,
)
from featcache.store.lock import StoreLock
from featcache.store.provenance import DatasetState, Provenance, known_arrays
from featcache.store.reader import FeatureStore, open_store, read_provenance
from featcache.fsutil import fsync_path, write_json_atomic
from featcache.store.records import VERIFY_LEVELS, still_holds
from featcache.store.writer import (
    StoreWriter,
    add_array,
    build_store,
    storage_error,
    write_store_attribute,
)

__all__ = [
    "PreparedStore",
    "carry_other_arrays",
    "clean_leftovers",
    "create_store",
    "open_existing_store",
    "prepare_store",
    "recorded_sources",
    "recover_swap",
    "swap_in",
    "unverified_shards",
]

log = logging.getLogger("featcache")

def _require_lock(path: Path) -> None:
    if not StoreLock.held(path):
        raise StoreError(f"store {path}: writers must hold its lock ({lock_path(path)}); take it with StoreLock")


def open_existing_store(path: str | Path, array: str = FEATURES) -> FeatureStore | None:
    """The ``array`` of the store at ``path``; ``None`` where nothing is there, or a store without that array; an
    error where something else is."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        return open_store(path, array=array)
    except MissingArrayError:
        return None
    except StoreError as err:
        if _written_by_featcache(path):
            raise DamagedStoreError(f"store {path} is damaged ({err}); replace it with --overwrite (featcache "
                                    "extract) or --rebuild (featcache run)") from None  # fmt: skip
        raise _not_a_store(path, err) from None


def _written_by_featcache(path: Path) -> bool:
    """A folder featcache wrote, whatever is damaged in it: its root metadata names the format, or its arrays hold
    shard records. Anything else is never replaced."""
    try:
        named = FORMAT_NAME in (path / METADATA).read_text(errors="replace")
    except OSError:
        named = False
    return named or any(path.glob(f"*/*/{RECORDS}"))


def _not_a_store(path: Path, err: StoreError) -> StoreMismatchError:
    return StoreMismatchError(f"{path} exists and is not a featcache store ({err}); choose another --out")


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
        _remove_old(staging)  # a half-built store: a failure to remove it is said, and retried next time
    if (path / METADATA).is_file():
        try:
            _, arrays = read_provenance(path)
        except StoreError as err:
            raise _not_a_store(path, err) from None
        for name, provenance in known_arrays(arrays).items():
            if provenance.format_version >= 2:
                StoreWriter(path, name).recover()
    return len(leftovers) + len(stagings)


def create_store(
    path: str | Path, provenance: Provenance, episode_index: np.ndarray, frame_index: np.ndarray
) -> StoreWriter:
    """Create a store atomically: built beside ``path``, then renamed into place. Takes the lock itself."""
    path = Path(path)
    with StoreLock(path):
        if path.exists():
            raise StoreError(f"{path} already exists")
        staging = staging_path(path, uuid.uuid4().hex[:8])
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            build_store(staging, provenance, episode_index, frame_index)
            os.rename(staging, path)
            fsync_path(path.parent)
        except OSError as err:
            _remove_old(staging)  # the error that matters is the one raised below; this one is logged
            raise storage_error("create store", path, err) from err
        return StoreWriter(path, provenance.layout.array)


@dataclass
class PreparedStore:
    writer: StoreWriter
    path: Path  # where shards go: the store itself, or the replacement built beside it
    final: Path  # the store readers open
    grew_from_frames: int | None = None
    # The store's other arrays, made from the dataset before it changed: rebuilt into the same replacement, or not
    # carried into it.
    stale: dict[str, Provenance] = field(default_factory=dict)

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


def _of_another_dataset(path: Path, wanted: Provenance, fingerprint_of: Callable[[int], str],
                        strict: bool) -> dict[str, Provenance]:  # fmt: skip
    """The store's other arrays made from a dataset that is not the same as, or grown from, ``wanted``'s. Not
    ``strict``: an earlier state of it, still in that array's history, will do."""
    _, arrays = read_provenance(path)
    others = {}
    for other, provenance in known_arrays(arrays).items():
        recorded = provenance.dataset
        if other == wanted.layout.array:
            continue
        if wanted.dataset.num_episodes >= recorded.num_episodes:
            same = fingerprint_of(recorded.num_episodes) == recorded.fingerprint
        else:
            same = not strict and wanted.dataset.version in recorded.history
        if not same:
            others[other] = provenance
    return others


def _same_dataset(recorded: DatasetState, wanted: DatasetState) -> bool:
    """Whether ``wanted`` is where ``recorded``'s dataset is now (its content may have changed since)."""
    return recorded.root == wanted.root or (recorded.repo_id == wanted.repo_id and not wanted.repo_id.startswith("local/"))


def _check_other_arrays(path: Path, wanted: Provenance, fingerprint_of: Callable[[int], str], strict: bool,
                        skip: set[str]) -> None:  # fmt: skip
    """A store's arrays are of one dataset: refuse a dataset that is not the one each other array (but those in
    ``skip``) was made from."""
    for other, provenance in _of_another_dataset(path, wanted, fingerprint_of, strict).items():
        if other in skip:
            continue
        recorded = provenance.dataset
        raise DatasetChangedError(
            f"dataset {wanted.dataset.root} ({wanted.dataset.num_episodes} episodes) is not the one the {other} "
            f"array of store {path} was made from ({recorded.num_episodes} episodes, fingerprint "
            f"{recorded.fingerprint[:19]}…): a store's arrays are of one dataset; rebuild them with --rebuild "
            "(featcache run) or --overwrite (featcache extract), which recompute every array of the store, or "
            "choose another --out"
        )


def _holds_these_rows(store: FeatureStore, wanted: Provenance, fingerprint_of: Callable[[int], str]) -> bool:
    """Whether ``store``'s array is what ``wanted`` would make: the same identity, of the same (or a grown) dataset."""
    if store.provenance.identity_differences(wanted):
        return False
    try:
        _check_dataset(store, wanted, fingerprint_of, "")
    except DatasetChangedError:
        return False
    return True


def _resumable_rebuild(target: Path, wanted: Provenance, fingerprint_of: Callable[[int], str],
                       content_changed: Callable[[Path], str | None]) -> FeatureStore | None:  # fmt: skip
    """A replacement left by a rebuild that was cut short, if it is one for ``wanted`` (``None``, with the
    replacement kept, where it holds only other arrays rebuilt for the same dataset: ``wanted``'s is added to it);
    anything else there goes."""
    try:
        staged = open_existing_store(target, wanted.layout.array)
        if staged is not None and not staged.provenance.identity_differences(wanted):
            _check_dataset(staged, wanted, fingerprint_of, "")
            if content_changed(target) is None:
                return staged
        elif staged is None and (target / METADATA).is_file():
            if not _of_another_dataset(target, wanted, fingerprint_of, strict=True) and content_changed(target) is None:
                return None
    except StoreMismatchError:  # not a store, or one of another dataset: not this rebuild's
        pass
    # Any other error (the disk failing to read it) goes up: a replacement is never deleted for a read error.
    try:
        shutil.rmtree(target)
    except FileNotFoundError:
        pass
    except OSError as err:
        raise storage_error("remove the stale replacement", target, err) from err
    return None


def prepare_store(
    path: str | Path,
    wanted: Provenance,
    frame_indices: tuple[np.ndarray, np.ndarray],
    fingerprint_of: Callable[[int], str],
    rebuild: bool = False,
    rebuild_identical: bool = False,
    content_changed: Callable[[Path], str | None] = lambda path: None,
) -> PreparedStore:
    """Create, resume or grow the array ``wanted`` describes in the store at ``path`` (adding it to a store that
    holds only the other array); with ``rebuild``, the same for a replacement beside it (resumed if a rebuild was
    cut short; unless ``rebuild_identical``, only where the array there differs from ``wanted``), which ``swap_in``
    puts in place, with the store's other arrays, once it is complete.

    ``content_changed(store)`` says what changed in the dataset files a store's rows were decoded from (``None``:
    nothing). An array made with other settings is refused naming each field; so is a dataset whose first episodes
    or content changed, or one that is not the dataset of the store's other arrays. With ``rebuild``, those other
    arrays are ``PreparedStore.stale`` instead: the caller rebuilds them into the same replacement.
    """
    path = Path(path)
    _require_lock(path)
    recover_swap(path)
    try:
        existing, damaged = open_existing_store(path, wanted.layout.array), False
    except DamagedStoreError:
        if not rebuild:
            raise
        existing, damaged = None, True  # replaced whole: nothing of it is trusted, nothing of it is carried
    readable = path.exists() and not damaged
    changed = content_changed(path) if readable else None
    stale: dict[str, Provenance] = {}
    if rebuild and readable:
        _, arrays = read_provenance(path)
        others = {name: p for name, p in known_arrays(arrays).items() if name != wanted.layout.array}
        stale = others if changed else _of_another_dataset(path, wanted, fingerprint_of, strict=True)
        stale = {name: p for name, p in stale.items() if _same_dataset(p.dataset, wanted.dataset)}
    if rebuild and not rebuild_identical and not changed and not stale and existing is not None and (
        _holds_these_rows(existing, wanted, fingerprint_of)
    ):
        rebuild = False  # nothing to replace: the same settings, the same dataset; resumed and grown as it is
    target = rebuild_path(path) if rebuild and (existing is not None or damaged or stale) else path
    if target == path and existing is not None:
        differences = existing.provenance.identity_differences(wanted)
        if differences:
            raise StoreMismatchError(
                f"store {path} was made with other settings ({'; '.join(differences)}); "
                "replace it with --overwrite (featcache extract) or --rebuild (featcache run), or choose another --out"
            )
        _check_dataset(existing, wanted, fingerprint_of, "recompute the store with --overwrite (featcache extract) or "
                       "--rebuild (featcache run)")  # fmt: skip
    if readable:
        # A rebuild recomputes the other arrays of a dataset that changed, never those of another dataset.
        _check_other_arrays(path, wanted, fingerprint_of, strict=rebuild, skip=set(stale))
    if changed and not rebuild:
        raise DatasetChangedError(
            f"dataset {wanted.dataset.root}: {changed} since store {path} was made from it; recompute the store with "
            "--overwrite (featcache extract) or --rebuild (featcache run)"
        )
    if target != path:  # checked there, before anything is kept or removed
        existing = _resumable_rebuild(target, wanted, fingerprint_of, content_changed)
    if existing is None and not target.exists():
        return PreparedStore(create_store(target, wanted, *frame_indices), target, path, stale=stale)
    clean_leftovers(target)
    if existing is None:
        add_array(target, wanted, *frame_indices)
        return PreparedStore(StoreWriter(target, wanted.layout.array), target, path, stale=stale)
    writer = StoreWriter(target, wanted.layout.array)
    prepared = PreparedStore(writer, target, path, stale=stale)
    if wanted.dataset.num_episodes > existing.provenance.dataset.num_episodes:
        prepared.grew_from_frames = writer.layout.num_frames
        writer.grow(wanted, *frame_indices)
    elif (existing.provenance.dataset.root, existing.provenance.dataset.repo_id) != (
        wanted.dataset.root, wanted.dataset.repo_id
    ):
        writer.set_dataset(wanted.dataset)
    return prepared


def recorded_sources(path: str | Path) -> dict[str, set[tuple]]:
    """Every dataset file the shards of every array of the store at ``path`` were decoded from, with the
    ``(size, mtime_ns, sha256)`` entries their records give it (``ShardRecord.sources``)."""
    _, arrays = read_provenance(Path(path))
    found: dict[str, set[tuple]] = {}
    for name in known_arrays(arrays):
        store = open_store(path, array=name)
        for camera in store.cameras:
            for record in store.records(camera).values():
                for relative, entry in record.sources.items():
                    found.setdefault(relative, set()).add(tuple(entry))
    return found


def unverified_shards(store: FeatureStore, level: str) -> dict[str, list[int]]:
    """Recorded shards, per camera, with no verification record of their current bytes at ``level`` or above.

    A verification record holds only while the shard's file still holds the verified bytes: a file whose size is not
    its record's, or that changed after it was verified, is re-hashed, and counts as unverified if it differs."""
    wanted = VERIFY_LEVELS.index(level)
    unverified = {}
    for camera in store.cameras:
        shards = []
        for shard, record in sorted(store.complete_records(camera).items()):
            verified = store.verified(camera, shard)
            if verified is None or VERIFY_LEVELS.index(verified.level) < wanted or not _still_verified(
                store, camera, shard, record
            ):
                shards.append(shard)
        unverified[camera] = shards
    return unverified


def _still_verified(store: FeatureStore, camera: str, shard: int, record) -> bool:
    shard_file = store.path / store.layout.shard_key(camera, shard)
    verified = store.path / store.layout.verified_path(camera, shard)
    return still_holds(shard_file, ((record.checksum, record.nbytes),), verified)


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


def _link_or_copy(source: str, destination: str) -> None:
    try:
        os.link(source, destination)
    except OSError:  # a filesystem without hard links
        shutil.copy2(source, destination)


def carry_other_arrays(built: Path, path: Path, drop: Collection[str] = ()) -> None:
    """Give the replacement every array of the store at ``path`` that it does not hold itself, but those in
    ``drop``, as it is now: its files hard-linked (its shard files are never written in place, only replaced by
    rename), its provenance copied."""
    try:
        _, old = read_provenance(path)
    except StoreError as err:  # a damaged store being replaced (--overwrite): none of its arrays is trusted
        log.warning("store %s is damaged (%s): none of its arrays is carried into its replacement", path, err)
        return
    _, new = read_provenance(built)
    carried = {name: provenance for name, provenance in old.items() if name not in new and name not in drop}
    for name in sorted(set(old) - set(new) - set(carried)):
        log.warning("store %s: its %s array was made from the dataset before it changed; it is not carried into "
                    "the store's replacement", path, name)
    if not carried:
        return
    try:
        for name in carried:
            # Every camera folder holding the array: an opaque array's layout is not known here, its folders are.
            for camera in sorted(p.parent.parent.name for p in path.glob(f"*/{name}/{METADATA}")):
                if not (built / camera / METADATA).is_file():  # a camera only the carried array has
                    (built / camera).mkdir()
                    shutil.copy2(path / camera / METADATA, built / camera / METADATA)
                    for index in (EPISODE_INDEX, FRAME_INDEX):
                        shutil.copytree(path / camera / index, built / camera / index, copy_function=_link_or_copy)
                destination = built / camera / name
                if destination.exists():
                    shutil.rmtree(destination)
                shutil.copytree(path / camera / name, destination, copy_function=_link_or_copy)
        write_store_attribute(built, new | carried)
    except OSError as err:
        raise storage_error("carry the other arrays into", built, err) from err


def swap_in(built: str | Path, path: str | Path, drop: Collection[str] = ()) -> None:
    """Put a complete replacement in place of the store at ``path`` (with each array of the store it does not hold
    carried over unchanged, but those in ``drop``: made from the dataset before it changed), then delete the old
    store.

    One atomic exchange where the filesystem offers it: a reader opening ``path`` finds the old store or the new one,
    never neither. Elsewhere, two renames, with a moment between them when ``path`` is absent.
    """
    built, path = Path(built), Path(path)
    _require_lock(path)
    carry_other_arrays(built, path, drop)
    old = old_path(path, uuid.uuid4().hex[:8])
    # Names the replacement until the swap is over: after a crash, recover_swap tells by it whether what sits under
    # the rebuild's name is the replacement (not swapped yet) or the store it replaced (swapped).
    write_json_atomic(swap_marker_path(path), {"replacement": _store_ids(built)})
    if _exchange(built, path):
        os.rename(built, old)
    else:
        os.rename(path, old)  # a crash here leaves no store: recover_swap finishes the swap from the rebuild
        os.rename(built, path)
    fsync_path(path.parent)
    swap_marker_path(path).unlink()
    _remove_old(old)


def _store_ids(path: Path) -> dict[str, str | None]:
    _, arrays = read_provenance(path)
    return {name: p.store_id for name, p in known_arrays(arrays).items()}


def _remove_old(old: Path) -> None:
    """Remove a folder beside the store that is no store's any more (a replaced store, a half-built one); a failure
    is logged, not hidden, and the next writer tries again (``clean_leftovers``, ``recover_swap``)."""
    try:
        shutil.rmtree(old)
    except FileNotFoundError:
        pass
    except OSError as err:
        log.warning("could not remove %s (%s); the next run tries again", old, err.strerror or err)


def recover_swap(path: str | Path) -> None:
    """Finish or undo a swap a crash cut short, under the store's lock, before anything looks at the store.

    The store is there: what is left of the stores it replaced is removed. It is not (the two-rename fallback was cut
    between its renames): a complete replacement beside it is put in place; failing that, the store it replaced
    goes back."""
    path = Path(path)
    _require_lock(path)
    marker, rebuilt = swap_marker_path(path), rebuild_path(path)
    if marker.is_file():
        swapped = path.exists() and _store_ids(path) == json.loads(marker.read_text())["replacement"]
        if swapped and rebuilt.exists():  # cut between the exchange and the old store's rename
            os.rename(rebuilt, old_path(path, uuid.uuid4().hex[:8]))
        marker.unlink()
    olds = sorted(path.parent.glob(f".{path.name}.*{OLD_SUFFIX}"))
    if not path.exists():
        if (rebuilt / METADATA).is_file() and all(s.layout_complete() for s in _stores(rebuilt)):
            os.rename(rebuilt, path)
            log.warning("finished the swap of %s that a crash cut short: its replacement is in place", path)
        elif olds:
            os.rename(olds.pop(), path)
            log.warning("undid the swap of %s that a crash cut short: the store it was replacing is back", path)
        fsync_path(path.parent)
    for old in olds:
        _remove_old(old)


def _stores(path: Path) -> list[FeatureStore]:
    """Every known array of the store at ``path``."""
    _, arrays = read_provenance(path)
    return [open_store(path, array=name) for name in known_arrays(arrays)]
