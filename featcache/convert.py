"""``featcache convert``: a finished store's array re-encoded into a new store (``--target-dtype int8`` halves a
float16 store), without the teacher.

The new store has the same teacher, dataset, cameras, sharding and quarantine, its rows re-encoded shard by shard
from bytes checked against their records; shards are written and recorded as an extraction writes them, so a
conversion cut short resumes where it stopped (under the new store's lock), and the new store is published only
once every shard is there. The source's other arrays are carried as they are (hard links). Converting is
deterministic: the same source gives the same bytes.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from featcache.arrays import array_kind
from featcache.errors import BadInputError, StoreError
from featcache.fsutil import now
from featcache.store import (
    QuarantineEntry,
    StoreLock,
    carry_other_arrays,
    open_existing_store,
    open_store,
    prepare_store,
)

__all__ = ["ConvertSummary", "convert_store"]

log = logging.getLogger("featcache")


@dataclass
class ConvertSummary:
    store: str
    out: str
    array: str
    target_dtype: str
    shards_converted: int = 0
    shards_skipped: int = 0  # already converted by a run that was cut short
    bytes_before: int = 0
    bytes_after: int = 0
    carried_arrays: list[str] = field(default_factory=list)
    published: bool = False

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def convert_store(store: str | Path, out: str | Path, target_dtype: str, *, array: str) -> ConvertSummary:
    """Write ``store``'s ``array`` with rows stored as ``target_dtype`` into the store ``out`` (created, or resumed
    where a conversion was cut short), then publish it."""
    store, out = Path(store), Path(out)
    source = open_store(store, array=array)
    if not source.is_complete:
        raise BadInputError(f"store {store} is not complete (published {source.num_frames} of "
                            f"{source.layout.num_frames} frames): finish it (featcache extract) before converting")  # fmt: skip
    if source.layout.dtype == target_dtype:
        raise BadInputError(f"store {store}: its {array} array is {target_dtype} already")
    kind = array_kind(array)
    if source.layout.dtype != kind.dtype:  # its rows would carry the encoding's error under an extraction's name
        raise BadInputError(f"store {store}: its {array} array is {source.layout.dtype}; convert re-encodes exact "
                            f"rows only (extract a {kind.dtype} store to have them back)")  # fmt: skip
    if target_dtype not in kind.encodings:
        raise BadInputError(f"--target-dtype {target_dtype}: the {array} array is stored as "
                            f"{' or '.join((kind.dtype, *kind.encodings))}")  # fmt: skip
    if out.resolve() == store.resolve():
        raise BadInputError("--out must be a new store, not the store converted")
    layout = replace(source.layout, dtype=target_dtype)
    provenance = source.provenance
    # Named in the new store's provenance: a resumed conversion continues only a conversion of the same store.
    origin = f"{provenance.layout.dtype} store {provenance.store_id}"
    software = provenance.software | {"converted_from": origin}
    wanted = replace(provenance, layout=layout, software=software, created_at=now(), published=None, quarantine=(),
                     store_id=None)  # fmt: skip
    # Each array's dataset state, as the checks of the new store's other (carried) arrays ask for them.
    known = {p.dataset.num_episodes: p.dataset.fingerprint for p in source.arrays.values()}
    first = layout.cameras[0]
    indices = (source.episode_index(first), source.frame_index(first))
    summary = ConvertSummary(str(store), str(out), array, target_dtype)
    with StoreLock(out):
        existing = open_existing_store(out, array=array)
        if out.exists() and (existing is None or existing.provenance.software.get("converted_from") != origin):
            raise BadInputError(f"--out {out} holds a store that is not a conversion of {store} cut short; choose a "
                                "new --out")  # fmt: skip
        if existing is not None and existing.provenance.dataset.fingerprint != provenance.dataset.fingerprint:
            # The source grew (or was rebuilt) since the conversion was cut short: its rows are not those converted.
            before, after = existing.provenance.dataset, provenance.dataset
            raise BadInputError(
                f"--out {out} holds a conversion of {store} cut short when {store} held {before.num_episodes} "
                f"episodes (dataset fingerprint {before.fingerprint}); it holds {after.num_episodes} now (fingerprint "
                f"{after.fingerprint}): remove the unfinished {out} and convert again, or convert into another --out"
            )
        prepared = prepare_store(out, wanted, indices, lambda episodes: known.get(episodes, ""))
        writer = prepared.writer
        for camera in layout.cameras:
            done = writer.book.complete_records(camera)
            # Shards in order: the camera's first shard fixes its encoding state, as in an extraction.
            for shard in range(layout.num_shards):
                record, rows = source.recorded_rows(camera, shard)
                summary.bytes_before += record.nbytes
                if shard in done:
                    summary.shards_skipped += 1
                    summary.bytes_after += done[shard].nbytes
                    continue
                written = writer.write_shard(camera, shard, writer.encode(camera, rows), record.quarantined,
                                             record.sources)  # fmt: skip
                summary.shards_converted += 1
                summary.bytes_after += written.nbytes
        writer.add_quarantine([QuarantineEntry(q.camera, q.episode, q.error) for q in provenance.quarantine])
        carried = sorted(set(source.arrays) - {array} - set(open_store(out, array=array).arrays))
        if carried:
            for name in carried:
                _check_carried(store, out, name)
            carry_other_arrays(out, store)
        summary.carried_arrays = carried
        writer.publish()
        summary.published = True
    log.info("convert: %s → %s (%s %s): %d shards converted, %d already, %.1f → %.1f MiB", store, out, array,
             target_dtype, summary.shards_converted, summary.shards_skipped, summary.bytes_before / 2**20,
             summary.bytes_after / 2**20)  # fmt: skip
    return summary


def _check_carried(store: Path, out: Path, array: str) -> None:
    """Refuse to carry an array whose shard files are not the bytes their records name: a hard link carries damage
    as it is, and the conversion would publish it under a new store's name."""
    carried = open_store(store, array=array)
    for camera in carried.cameras:
        for shard in sorted(carried.book.complete_records(camera)):
            try:
                carried.verify_shard(camera, shard)
            except StoreError as err:
                raise StoreError(f"convert: the {array} array carried from {store} fails verification ({err}); "
                                 f"nothing is published: repair {store} (featcache verify {store} says how), then "
                                 f"convert again into {out}") from None  # fmt: skip
