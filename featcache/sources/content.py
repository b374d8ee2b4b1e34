"""A dataset's content, not only its metadata: what a store's rows were decoded from, by sha256.

The unit is what a camera's frames are decoded from: a video file (``videos/…/file-000.mp4``), or one column of a
parquet file (``data/…/file-000.parquet#observation.images.wrist``: the image bytes of every row, so that adding
or rewriting another column, such as actions or labels, changes nothing the targets depend on). A shard task
hashes each unit it decodes frames from *before* decoding them and keeps the digest in the shard's record with the
file's (size, mtime_ns): a file changed after it was hashed is then found changed later, never recorded as what
was read. Every later run (and glad-train) checks those files cheaply: by (size, mtime_ns) against the records and
what a check last found (a small cache file the caller names: the store's ``dataset-files.json``), re-hashing only a unit whose file's
size or time differs. A unit whose bytes differ is a change of every old episode it holds.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from collections.abc import Callable, Mapping
from pathlib import Path

import pyarrow.parquet as pq

from featcache.errors import SourceError, listed
from featcache.sources.base import DatasetInfo
from featcache.fsutil import checksum_file, write_json_atomic

__all__ = ["changed_episodes", "changed_units", "column_unit", "content_check", "unit_entry"]

_COLUMN = "#"

# Per process, by what the file is now: a worker hashes each unit once however many of its shards read it.
_HASHED: dict[tuple[str, str, int, int, int], str] = {}
_HASHING = threading.Lock()


def column_unit(relative: str | Path, column: str) -> str:
    """The unit of one column of a parquet file."""
    return f"{relative}{_COLUMN}{column}"


def _file_of(root: Path, unit: str, files: Mapping[str, str]) -> Path:
    """The file holding ``unit`` now: ``files`` maps a unit's name to its file where the two differ (an RLDS
    shard, named without its ``-of-N``, which grows when a shard is added)."""
    name = unit.partition(_COLUMN)[0]
    return root / files.get(name, name)


def _digest(path: Path, unit: str) -> str:
    column = unit.partition(_COLUMN)[2]
    if not column:
        return checksum_file(path)[0]
    digest = hashlib.sha256()
    try:
        for batch in pq.ParquetFile(path).iter_batches(columns=[column], batch_size=256):
            for value in batch.column(0).to_pylist():  # each image's bytes, length first
                data = value["bytes"] if isinstance(value, dict) else value
                data = data if isinstance(data, bytes) else json.dumps(data, sort_keys=True).encode()
                digest.update(len(data).to_bytes(8, "little") + data)
    except Exception as err:  # pyarrow's errors for corrupt files vary by what is broken
        raise SourceError(f"cannot read {path}: {' '.join(str(err).split())}") from None
    return f"sha256:{digest.hexdigest()}"


def _unit_sha256(path: Path, unit: str) -> str:
    """The digest of a unit (in the file at ``path``), computed once per process while the file's inode, size and
    mtime stay the same."""
    found = os.stat(path)
    key = (str(path), unit.partition(_COLUMN)[2], found.st_ino, found.st_size, found.st_mtime_ns)
    with _HASHING:
        known = _HASHED.get(key)
    if known is None:
        known = _digest(path, unit)
        with _HASHING:
            _HASHED[key] = known
    return known


def unit_entry(root: str | Path, unit: str, files: Mapping[str, str]) -> list:
    """What a record keeps of a unit it decoded: ``[size, mtime_ns, sha256]``, taken before the unit is decoded
    (``files``: ``DatasetInfo.unit_files``)."""
    path = _file_of(Path(root), unit, files)
    found = os.stat(path)
    return [found.st_size, found.st_mtime_ns, _unit_sha256(path, unit)]


def _read_cache(path: Path | None) -> dict[str, list]:
    if path is None:
        return {}
    try:
        cache = json.loads(path.read_text())
    except (OSError, ValueError):  # none yet, or unreadable: it only saves work, so the units are hashed again
        return {}
    return cache if isinstance(cache, dict) else {}


def changed_units(root: str | Path, recorded: Mapping[str, set[tuple]], files: Mapping[str, str],
                  cache: Path | None = None, update_cache: bool = False,
                  full: bool = False) -> dict[str, str]:  # fmt: skip
    """Units of the dataset at ``root`` whose bytes are not the ones recorded (``recorded``: unit → the
    ``(size, mtime_ns, sha256)`` entries the store's records give it; ``files``: ``DatasetInfo.unit_files``), each
    with what is wrong. A unit is re-hashed
    only where its file's size and mtime are neither a record's nor what ``cache`` remembers of an earlier check;
    ``update_cache`` (under the store's lock) remembers what this check hashed; ``full`` re-hashes every unit,
    whatever its size and mtime say (``featcache verify --content``)."""
    root = Path(root)
    remembered = _read_cache(cache)
    changed, learned = {}, False
    for unit, entries in sorted(recorded.items()):
        digests = {entry[2] for entry in entries}
        if len(digests) > 1:
            changed[unit] = "the store's shards were decoded from different versions of it"
            continue
        (digest,) = digests
        path = _file_of(root, unit, files)
        try:
            found = os.stat(path)
        except FileNotFoundError:
            changed[unit] = "it is gone"
            continue
        now = [found.st_size, found.st_mtime_ns, digest]
        if not full and (tuple(now) in {tuple(entry) for entry in entries} or remembered.get(unit) == now):
            continue
        try:
            sha = _digest(path, unit) if full else _unit_sha256(path, unit)
        except (OSError, SourceError) as err:
            changed[unit] = f"it cannot be read: {err}"
            continue
        if sha != digest:
            changed[unit] = f"sha256 {_short(sha)}, the store read {_short(digest)}"
            continue
        remembered[unit], learned = now, True
    if update_cache and learned and cache is not None:
        write_json_atomic(cache, remembered)
    return changed


def _short(digest: str) -> str:
    return digest.partition(":")[2][:12] + "…"


def changed_episodes(info: DatasetInfo, changed: Mapping[str, str], num_episodes: int) -> str | None:
    """One line naming the first ``num_episodes`` episodes of ``info`` that a changed unit holds, or ``None``."""
    if not changed:
        return None
    hit: dict[str, list[int]] = {}
    for episode, units in enumerate(info.episode_files[:num_episodes]):
        for unit in set(units.values()):
            if unit in changed:
                hit.setdefault(unit, []).append(episode)
    named = [
        f"episode{'s' if len(episodes) > 1 else ''} {listed(episodes)} ({unit}: {changed[unit]})"
        for unit, episodes in hit.items()
    ] or [f"{unit} ({why})" for unit, why in changed.items()]
    more = f" and {len(named) - 3} more" if len(named) > 3 else ""
    return f"the content of {'; '.join(named[:3])}{more} changed"


def content_check(info: DatasetInfo, recorded: Callable[[Path], Mapping[str, set[tuple]]], cache_name: str,
                  update_cache: bool) -> Callable[[Path], str | None]:  # fmt: skip
    """What changed in what the rows of a store (given its path) were decoded from, in ``info``'s dataset, as one
    line naming the episodes (``prepare_store``'s ``content_changed``). The store's own parts are the caller's to
    name: ``recorded`` (``featcache.store.recorded_sources``) gives what a store's records say each unit was, and
    ``cache_name`` is the file in the store's folder that remembers what a check found (``{unit: [size, mtime_ns,
    sha256]}``: ``featcache.store.layout.DATASET_FILES``); ``update_cache`` only under the store's lock."""

    def changed(path: Path) -> str | None:
        units = changed_units(info.root, recorded(path), info.unit_files, Path(path) / cache_name, update_cache)
        return changed_episodes(info, units, len(info.episodes))

    return changed
