"""Swapping a replacement store into place, and carrying the arrays it does not hold over from the store it replaces.

A replacement (``--overwrite``, ``featcache run --rebuild``, a dataset that changed) is built beside the store
(``rebuild_path``); once complete and published, ``swap_in`` carries the store's other arrays into it and swaps it in,
atomically where the filesystem can; ``recover_swap`` finishes or undoes a swap a crash cut short. All under the
store's lock.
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
from collections.abc import Collection
from pathlib import Path

from featcache.errors import StoreError
from featcache.fsutil import fsync_path, write_json_atomic
from featcache.store.layout import (
    EPISODE_INDEX,
    FRAME_INDEX,
    METADATA,
    OLD_SUFFIX,
    old_path,
    rebuild_path,
    swap_marker_path,
)
from featcache.store.lock import require_lock
from featcache.store.provenance import known_arrays
from featcache.store.reader import FeatureStore, open_store, read_provenance
from featcache.store.writer import storage_error, write_store_attribute

__all__ = ["carry_other_arrays", "recover_swap", "remove_old", "swap_in"]

log = logging.getLogger("featcache")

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
    require_lock(path)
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
    remove_old(old)


def _store_ids(path: Path) -> dict[str, str | None]:
    _, arrays = read_provenance(path)
    return {name: p.store_id for name, p in known_arrays(arrays).items()}


def remove_old(old: Path) -> None:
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
    require_lock(path)
    marker, rebuilt = swap_marker_path(path), rebuild_path(path)
    if marker.is_file():
        swapped = path.exists() and _store_ids(path) == json.loads(marker.read_text())["replacement"]
        if swapped and rebuilt.exists():  # cut between the exchange and the old store's rename
            os.rename(rebuilt, old_path(path, uuid.uuid4().hex[:8]))
        marker.unlink()
    olds = sorted(path.parent.glob(f".{path.name}.*{OLD_SUFFIX}"))
    if not path.exists():
        if (rebuilt / METADATA).is_file() and all(s.book.layout_complete() for s in _stores(rebuilt)):
            os.rename(rebuilt, path)
            log.warning("finished the swap of %s that a crash cut short: its replacement is in place", path)
        elif olds:
            os.rename(olds.pop(), path)
            log.warning("undid the swap of %s that a crash cut short: the store it was replacing is back", path)
        fsync_path(path.parent)
    for old in olds:
        remove_old(old)


def _stores(path: Path) -> list[FeatureStore]:
    """Every known array of the store at ``path``."""
    _, arrays = read_provenance(path)
    return [open_store(path, array=name) for name in known_arrays(arrays)]
