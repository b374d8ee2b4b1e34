"""A store's life under its lock: create, resume, grow, add to, or rebuild beside it (as ``featcache.store.plan``
decides), then publish and swap in.

Every function here that changes a store requires the store's lock (``StoreLock``), held by the calling process;
workers only ever write their own shards (``StoreWriter.write_shard``).
"""

from __future__ import annotations

import logging
import os
import shutil
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from featcache.errors import DamagedStoreError, MissingArrayError, StoreError, StoreMismatchError
from featcache.fsutil import fsync_path
from featcache.store.layout import (
    FORMAT_NAME,
    METADATA,
    PARTIAL_SUFFIX,
    RECORDS,
    STAGING_SUFFIX,
    TEMP_SUFFIX,
    rebuild_path,
    staging_path,
)
from featcache.store.lock import StoreLock, require_lock
from featcache.store.plan import Action, Found, HeldArray, OtherArray, plan_store, settle
from featcache.store.provenance import DatasetState, Provenance, Published, known_arrays
from featcache.store.reader import FeatureStore, open_store, read_provenance
from featcache.store.swap import recover_swap, remove_old, swap_in
from featcache.store.writer import StoreWriter, add_array, build_store, storage_error

__all__ = [
    "PreparedStore",
    "clean_leftovers",
    "create_store",
    "open_existing_store",
    "prepare_store",
    "publish_and_swap",
    "recorded_sources",
    "survey_store",
]

log = logging.getLogger("featcache")


def open_existing_store(path: str | Path, *, array: str) -> FeatureStore | None:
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
    require_lock(path)
    leftovers = [*path.rglob(f"*{TEMP_SUFFIX}"), *path.rglob(f"*{PARTIAL_SUFFIX}")] if path.is_dir() else []
    for leftover in leftovers:
        leftover.unlink(missing_ok=True)
    stagings = list(path.parent.glob(f".{path.name}.*{STAGING_SUFFIX}"))
    for staging in stagings:
        remove_old(staging)  # a half-built store: a failure to remove it is said, and retried next time
    if (path / METADATA).is_file():
        try:
            _, arrays = read_provenance(path)
        except StoreError as err:
            raise _not_a_store(path, err) from None
        for name, provenance in known_arrays(arrays).items():
            if provenance.format_version >= 2:
                StoreWriter(path, array=name).recover()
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
            remove_old(staging)  # the error that matters is the one raised below; this one is logged
            raise storage_error("create store", path, err) from err
        return StoreWriter(path, array=provenance.layout.array)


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


def _dataset_change(store: FeatureStore, wanted: Provenance, fingerprint_of: Callable[[int], str]) -> str | None:
    """Why ``store``'s array is not of ``wanted``'s dataset (its first episodes changed); None: the same dataset, or
    one grown from it."""
    known = store.provenance.dataset.num_episodes
    if wanted.dataset.num_episodes >= known and fingerprint_of(known) == store.provenance.dataset.fingerprint:
        return None
    now = fingerprint_of(min(known, wanted.dataset.num_episodes))
    return (f"dataset {wanted.dataset.root}: its first {known} episodes are no longer those store {store.path} was "
            f"made from (fingerprint {store.provenance.dataset.fingerprint}, now {now})")  # fmt: skip


def _held(store: FeatureStore, wanted: Provenance, fingerprint_of: Callable[[int], str],
          verify_level: str | None) -> HeldArray:  # fmt: skip
    recorded = store.provenance.dataset
    up_to_date = (
        verify_level is not None
        and store.is_complete
        and store.published.fingerprint == wanted.dataset.fingerprint
        and not any(store.book.unverified(verify_level).values())
    )
    return HeldArray(
        differences=tuple(store.provenance.identity_differences(wanted)),
        dataset_changed=_dataset_change(store, wanted, fingerprint_of),
        grows=wanted.dataset.num_episodes > recorded.num_episodes,
        moved=(recorded.root, recorded.repo_id) != (wanted.dataset.root, wanted.dataset.repo_id),
        up_to_date=up_to_date,
    )


def _same_place(recorded: DatasetState, wanted: DatasetState) -> bool:
    """Whether ``wanted`` is where ``recorded``'s dataset is now (its content may have changed since)."""
    return recorded.root == wanted.root or (recorded.repo_id == wanted.repo_id and not wanted.repo_id.startswith("local/"))


def _other_arrays(path: Path, wanted: Provenance, fingerprint_of: Callable[[int], str]) -> dict[str, OtherArray]:
    """The store's other arrays against ``wanted``'s dataset: of it (or grown into it), an earlier state of it still
    in the array's history, or another dataset."""
    _, arrays = read_provenance(path)
    others = {}
    for name, provenance in known_arrays(arrays).items():
        if name == wanted.layout.array:
            continue
        recorded = provenance.dataset
        if wanted.dataset.num_episodes >= recorded.num_episodes:
            another = unrelated = fingerprint_of(recorded.num_episodes) != recorded.fingerprint
        else:
            another, unrelated = True, wanted.dataset.version not in recorded.history
        others[name] = OtherArray(
            same_place=_same_place(recorded, wanted.dataset),
            of_another_dataset=another,
            of_an_unrelated_dataset=unrelated,
            refusal=f"dataset {wanted.dataset.root} ({wanted.dataset.num_episodes} episodes) is not the one the "
            f"{name} array of store {path} was made from ({recorded.num_episodes} episodes, fingerprint "
            f"{recorded.fingerprint}): a store's arrays are of one dataset; rebuild them with --rebuild "
            "(featcache run) or --overwrite (featcache extract), which recompute every array of the store, or "
            "choose another --out",
        )
    return others


def survey_store(
    path: str | Path,
    wanted: Provenance,
    fingerprint_of: Callable[[int], str],
    content_changed: Callable[[Path], str | None] = lambda path: None,
    rebuild: bool = False,
    verify_level: str | None = None,
) -> Found:
    """What is at ``path`` against the array ``wanted`` describes, for ``plan_store``; a swap a crash cut short is
    finished first. A damaged store is refused unless it is to be rebuilt. ``verify_level``: whether the array is
    verified at that level counts towards its being up to date (``featcache run``); None: it never is."""
    path = Path(path)
    require_lock(path)
    recover_swap(path)
    try:
        existing, damaged = open_existing_store(path, array=wanted.layout.array), False
    except DamagedStoreError:
        if not rebuild:
            raise
        existing, damaged = None, True  # replaced whole: nothing of it is trusted, nothing of it is carried
    readable = path.exists() and not damaged
    return Found(
        path=str(path),
        dataset=wanted.dataset.root,
        exists=path.exists(),
        damaged=damaged,
        array=None if existing is None else _held(existing, wanted, fingerprint_of, verify_level),
        content_changed=content_changed(path) if readable else None,
        others=_other_arrays(path, wanted, fingerprint_of) if readable else {},
    )


def _resumable_rebuild(target: Path, wanted: Provenance, fingerprint_of: Callable[[int], str],
                       content_changed: Callable[[Path], str | None]) -> FeatureStore | None:  # fmt: skip
    """A replacement left by a rebuild that was cut short, if it is one for ``wanted`` (``None``, with the
    replacement kept, where it holds only other arrays rebuilt for the same dataset: ``wanted``'s is added to it);
    anything else there goes."""
    try:
        staged = open_existing_store(target, array=wanted.layout.array)
        if staged is not None and not staged.provenance.identity_differences(wanted):
            if _dataset_change(staged, wanted, fingerprint_of) is None and content_changed(target) is None:
                return staged
        elif staged is None and (target / METADATA).is_file():
            others = _other_arrays(target, wanted, fingerprint_of).values()
            if not any(other.of_another_dataset for other in others) and content_changed(target) is None:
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
    holds only other arrays); with ``rebuild``, the same for a replacement beside it (resumed if a rebuild was cut
    short; unless ``rebuild_identical``, only where the array there differs from ``wanted``), which ``swap_in`` puts
    in place, with the store's other arrays, once it is complete (``featcache.store.plan`` decides which).

    ``content_changed(store)`` says what changed in the dataset files a store's rows were decoded from (``None``:
    nothing). An array made with other settings is refused naming each field; so is a dataset whose first episodes
    or content changed, or one that is not the dataset of the store's other arrays. With ``rebuild``, those other
    arrays are ``PreparedStore.stale`` instead: the caller rebuilds them into the same replacement.
    """
    path = Path(path)
    found = survey_store(path, wanted, fingerprint_of, content_changed, rebuild)
    plan = plan_store(found, rebuild, rebuild_identical)
    held = known_arrays(read_provenance(path)[1]) if plan.stale else {}
    stale = {name: held[name] for name in plan.stale}
    if not plan.replacing:
        return _carry_out(plan.action, path, path, wanted, frame_indices, stale, plan.relocate)
    target = rebuild_path(path)  # checked there, before anything is kept or removed
    staged = _resumable_rebuild(target, wanted, fingerprint_of, content_changed)
    there = None if staged is None else _held(staged, wanted, fingerprint_of, None)
    return _carry_out(settle(target.exists(), there), target, path, wanted, frame_indices, stale,
                      there is not None and there.moved)  # fmt: skip


def _carry_out(action: Action, target: Path, final: Path, wanted: Provenance,
               frame_indices: tuple[np.ndarray, np.ndarray], stale: dict[str, Provenance],
               relocate: bool) -> PreparedStore:  # fmt: skip
    """The store at ``target`` created, added to, grown or resumed, ready for its shards."""
    if action is Action.CREATE:
        return PreparedStore(create_store(target, wanted, *frame_indices), target, final, stale=stale)
    clean_leftovers(target)
    if action is Action.ADD:
        add_array(target, wanted, *frame_indices)
        return PreparedStore(StoreWriter(target, array=wanted.layout.array), target, final, stale=stale)
    writer = StoreWriter(target, array=wanted.layout.array)
    prepared = PreparedStore(writer, target, final, stale=stale)
    if action is Action.GROW:
        prepared.grew_from_frames = writer.layout.num_frames
        writer.grow(wanted, *frame_indices)
    elif relocate:
        writer.set_dataset(wanted.dataset)
    return prepared


def publish_and_swap(writers: Sequence[StoreWriter], final: str | Path) -> list[Published]:
    """Publish each array the ``writers`` wrote (one store, every array complete and verified), then, where that
    store is a replacement built beside ``final``, swap it in."""
    published = [writer.publish() for writer in writers]
    if writers[0].path != Path(final):
        swap_in(writers[0].path, final)
    return published


def recorded_sources(path: str | Path) -> dict[str, set[tuple]]:
    """Every dataset file the shards of every array of the store at ``path`` were decoded from, with the
    ``(size, mtime_ns, sha256)`` entries their records give it (``ShardRecord.sources``)."""
    _, arrays = read_provenance(Path(path))
    found: dict[str, set[tuple]] = {}
    for name in known_arrays(arrays):
        store = open_store(path, array=name)
        for camera in store.cameras:
            for record in store.book.records(camera).values():
                for relative, entry in record.sources.items():
                    found.setdefault(relative, set()).add(tuple(entry))
    return found
