"""One task, run in a worker process (or in-process): decode a shard's frames, run the teacher, write the shard of
the teacher's array."""

from __future__ import annotations

import threading
import time
import zlib
from functools import lru_cache
from typing import Any

import numpy as np
import torch

from featcache.errors import SourceError
from featcache.runner.plan import ExtractJob, ShardReceipt, ShardUnit
from featcache.sources.base import FrameSource, SourceSpec, segments
from featcache.sources.content import unit_entry
from featcache.sources.formats import open_source
from featcache.store.writer import StoreWriter
from featcache.teachers.base import TeacherRecipe
from featcache.teachers.registry import load_teacher

__all__ = ["compute_shard", "gpu_of_worker", "run_unit"]


# A worker runs several tasks at once in threads (``threads_per_worker``): they share one source and one teacher per
# device, loaded once, and take turns on the device.
_LOADING = threading.Lock()
_DEVICE_LOCKS: dict[str, threading.Lock] = {}


@lru_cache(maxsize=2)
def _open_source(spec: SourceSpec, dataset_fingerprint: str) -> FrameSource:
    source = open_source(spec)
    if source.info.fingerprint != dataset_fingerprint:
        raise SourceError(f"dataset {source.root} changed since the run was planned; start the run again")
    return source


def _source(spec: SourceSpec, dataset_fingerprint: str) -> FrameSource:
    with _LOADING:
        return _open_source(spec, dataset_fingerprint)


def _teacher(spec: TeacherRecipe, device: str):
    with _LOADING:
        return load_teacher(spec, device), _DEVICE_LOCKS.setdefault(device, threading.Lock())


def gpu_of_worker(name: str, gpus: int) -> int:
    """Worker k of a LocalCluster takes GPU k (mod the count); any other name a GPU by a digest of it, the same in
    every process (Python's ``hash`` of a string is not)."""
    index = int(name) if name.isdigit() else zlib.crc32(name.encode())
    return index % gpus


def _device(requested: str) -> str:
    if requested != "cuda" or torch.cuda.device_count() <= 1:
        return requested
    try:
        from distributed import get_worker

        name = str(get_worker().name)
    except ValueError:  # not in a dask worker
        return "cuda:0"
    return f"cuda:{gpu_of_worker(name, torch.cuda.device_count())}"


def _decode_segments(
    job: ExtractJob, source: FrameSource, unit: ShardUnit, sources: dict[str, list]
) -> tuple[list[tuple[int, int, Any]], list[dict[str, Any]]]:
    """The teacher's inputs for each episode run in the shard's new rows, as ``(offset in shard, rows, inputs)``;
    with ``skip-episode``, the episodes that cannot be decoded instead, with their errors. Each file decoded from is
    hashed into ``sources`` first."""
    decoded, quarantined = [], []
    for segment in segments(source.info.episodes, unit.first_new, unit.stop):
        begin, end = segment.episode.start + segment.first, segment.episode.start + segment.stop
        content = source.info.episode_files[segment.episode.index][unit.camera]
        try:
            try:
                sources[content] = unit_entry(source.root, content, source.info.unit_files)
                unhashable = None
            except (OSError, SourceError) as err:
                unhashable = err  # decoding says what is wrong with the file, where it can
            inputs = job.teacher.decode(source, unit.camera, begin, end)
            if unhashable is not None:
                raise SourceError(f"cannot hash {content} (episode {segment.episode.index}): {unhashable}")
        except SourceError as err:
            if job.on_error != "skip-episode":
                raise
            quarantined.append({"episode": segment.episode.index, "error": str(err)})
            continue
        decoded.append((begin - unit.start, end - begin, inputs))
    return decoded, quarantined


def compute_shard(
    job: ExtractJob, unit: ShardUnit, writer: StoreWriter
) -> tuple[np.ndarray, list[dict[str, Any]], dict[str, list]]:
    """The shard's rows ``[frames, *row_shape]`` (rows kept from before the store grew copied from the verified
    shard, rows of quarantined episodes the fill value), the quarantined episodes (kept ones included), and the
    dataset files the rows were decoded from (``ShardRecord.sources``)."""
    if job.torch_threads and torch.get_num_threads() != job.torch_threads:
        torch.set_num_threads(job.torch_threads)
    source = _source(job.source, job.dataset_fingerprint)
    teacher, device_lock = _teacher(job.teacher, _device(job.device))
    layout = writer.layout
    rows = np.full((unit.stop - unit.start, *layout.stored_row_shape), layout.encoding.fill_value,
                   dtype=layout.stored_dtype)  # fmt: skip
    quarantined: list[dict[str, Any]] = []
    sources: dict[str, list] = {}
    if unit.kept:
        rows[: unit.kept] = writer.recorded_rows(unit.camera, unit.shard, unit.first_new)
        kept = writer.book.record(unit.camera, unit.shard)
        quarantined += kept.quarantined
        sources |= kept.sources
    decoded, newly_quarantined = _decode_segments(job, source, unit, sources)
    quarantined += newly_quarantined
    if decoded:
        frames = np.concatenate([np.arange(count) + unit.start + offset for offset, count, _ in decoded])
        inputs = job.teacher.join([part for _, _, part in decoded])
        computed = job.teacher.compute(teacher, inputs, job.batch_size, frames, unit.camera, device_lock)
        computed = writer.encode(unit.camera, computed)
        position = 0
        for offset, count, _ in decoded:
            rows[offset : offset + count] = computed[position : position + count]
            position += count
    return rows, quarantined, sources


def run_unit(job: ExtractJob, unit: ShardUnit) -> ShardReceipt:
    began = time.perf_counter()
    writer = StoreWriter(job.store, array=job.teacher.array)
    rows, quarantined, sources = compute_shard(job, unit, writer)
    record = writer.write_shard(unit.camera, unit.shard, rows, quarantined, sources)
    return ShardReceipt(unit.camera, unit.shard, unit.frames, time.perf_counter() - began, record.checksum, quarantined)
