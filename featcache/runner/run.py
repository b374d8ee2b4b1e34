"""Running an extraction: plan the shards left, execute them (in-process or on dask), summarise."""

from __future__ import annotations

import json
import logging
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from importlib.metadata import version
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

from featcache import __version__
from featcache.arrays import array_kind
from featcache.errors import BadInputError, FeatcacheError, StoreError
from featcache.fsutil import now
from featcache.options import ExtractOptions
from featcache.runner.executors import DaskExecutor, Executor, InProcess
from featcache.runner.plan import ExtractJob, ShardReceipt, ShardUnit, plan_units
from featcache.sources.base import DatasetInfo, FrameSource, SourceSpec, segments
from featcache.sources.content import content_check
from featcache.sources.formats import open_source
from featcache.store import (
    DatasetState,
    PreparedStore,
    Provenance,
    QuarantineEntry,
    ShardBook,
    StoreLayout,
    StoreLock,
    TeacherIdentity,
    open_existing_store,
    prepare_store,
    publish_and_swap,
    recorded_sources,
)
from featcache.store.layout import DATASET_FILES
from featcache.teachers.registry import spec_from_provenance

if TYPE_CHECKING:
    from featcache.teachers.base import TeacherRecipe

__all__ = [
    "ExtractFailed",
    "ExtractOptions",
    "ExtractSummary",
    "check_device",
    "extract",
    "make_executor",
    "store_layout",
    "wanted_provenance",
]

log = logging.getLogger("featcache")
LOG_EVERY_S = 30.0
_SOFTWARE = {"torch": "torch", "zarr": "zarr", "lerobot": "lerobot", "python_av": "av"}


@dataclass
class ExtractSummary:
    store: str
    frames: int = 0  # camera rows computed in this run: a frame's row on each camera (kept as named; camera_rows)
    frames_total: int = 0  # camera rows of the store (kept as named; camera_rows_total)
    array: str = ""  # the array this run fills (``rebuilt_arrays``: others it rebuilt)
    teacher: str = ""  # the teacher that fills it
    cameras: list[str] = field(default_factory=list)
    dataset_frames: int = 0  # the dataset's frames: each has a row on every camera
    shards_done: int = 0
    shards_skipped: int = 0
    shards_failed: int = 0
    seconds: float = 0.0
    frames_per_second: float = 0.0
    complete: bool = False
    published: bool = False
    grew_from_frames: int | None = None  # the store's size before this run appended new episodes
    failures: list[str] = field(default_factory=list)
    quarantined: list[dict[str, Any]] = field(default_factory=list)
    written_to: str = ""  # the store, or the replacement being built beside it (--overwrite, not yet swapped in)
    # Recorded shards whose bytes no longer matched their records: forgotten, and recomputed by this run.
    recomputed_damaged: dict[str, list[int]] = field(default_factory=dict)
    # The store's other arrays, rebuilt by this run since the dataset they were made from changed.
    rebuilt_arrays: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self) | {"camera_rows": self.frames, "camera_rows_total": self.frames_total}


class ExtractFailed(FeatcacheError):
    """Some shards could not be computed; every other shard is written and recorded."""

    exit_code = 3

    def __init__(self, summary: ExtractSummary) -> None:
        self.summary = summary
        first = summary.failures[0] if summary.failures else "unknown error"
        more = f" (and {summary.shards_failed - 1} more failed shards)" if summary.shards_failed > 1 else ""
        super().__init__(f"{first}{more}")


def wanted_provenance(info: DatasetInfo, teacher: TeacherRecipe, layout: StoreLayout) -> Provenance:
    """The provenance a store of ``info`` made by ``teacher`` has; ``published`` stays empty until it is complete."""
    return Provenance(
        teacher=TeacherIdentity.from_dict(teacher.provenance()),
        dataset=DatasetState.from_dict(info.provenance()),
        layout=layout,
        software={name: version(pkg) for name, pkg in _SOFTWARE.items()} | {"featcache": __version__},
        created_at=now(),
    )


def store_layout(info: DatasetInfo, teacher: TeacherRecipe, options: ExtractOptions) -> StoreLayout:
    """The layout of the array ``teacher`` fills."""
    kind = array_kind(teacher.array)
    # The default (float16) is each kind's own dtype: latent actions stay uint8 codes.
    if options.target_dtype != ExtractOptions.target_dtype and options.target_dtype not in kind.encodings:
        raise BadInputError(f"--target-dtype {options.target_dtype}: the {teacher.array} array is stored as "
                            f"{kind.dtype} only")  # fmt: skip
    return StoreLayout(
        cameras=info.cameras,
        num_frames=info.num_frames,
        row_shape=teacher.row_shape,
        frames_per_shard=options.frames_per_shard,
        compressor=options.compressor,
        array=teacher.array,
        dtype=options.target_dtype if options.target_dtype in kind.encodings else None,
    )


def check_device(options: ExtractOptions, setting: str = "--device {}") -> None:
    """Refuse, before any work and before anything is recorded, a CUDA device this machine does not have (a run on
    an existing cluster, ``--scheduler``, is its workers' business). ``setting`` is how the user set the device,
    ``{}`` its value (a job spec's ``[cluster] device = "{}"``): the refusal names it, and the fix."""
    device = options.device
    if not device.startswith("cuda") or options.scheduler is not None:
        return
    import torch

    count, index = torch.cuda.device_count(), int(device.partition(":")[2] or 0)
    if count == 0:
        raise BadInputError(f"{setting.format(device)}: no CUDA device is visible here; use {setting.format('cpu')}")
    if index >= count:
        raise BadInputError(f"{setting.format(device)}: this machine has {count} CUDA device(s), cuda:0 to "
                            f"cuda:{count - 1}")  # fmt: skip


def make_executor(options: ExtractOptions) -> Executor:
    """``--workers`` unset: one worker per GPU with ``--device cuda``, in-process on the CPU."""
    workers = options.workers
    if workers is None and options.device.startswith("cuda"):
        import torch

        workers = torch.cuda.device_count() if options.device == "cuda" else 1
        if workers == 0:
            raise BadInputError("--device cuda, but no CUDA device is visible")
    if options.scheduler is None and not workers:
        return InProcess(options.threads_per_worker)
    return DaskExecutor(
        workers or 1, options.threads_per_worker, options.scheduler, options.max_in_flight, options.worker_failures
    )


def extract(
    source: SourceSpec, teacher: TeacherRecipe, options: ExtractOptions, dataset: FrameSource | None = None
) -> ExtractSummary:
    """Compute every shard of ``teacher``'s array (VGGT's ``features``, or the LAM's ``latent_actions``) not yet in
    the store at ``options.out``; a rerun skips finished shards, and the store's other arrays are left as they are.
    A rebuild (``options.overwrite``) of a store whose dataset changed rebuilds its other arrays too, each with the
    teacher its provenance names. Holds the store's lock throughout (``LockHeldError`` where another process writes
    it). ``dataset``: the source, where the caller has already opened ``source`` (pinned to its commit) and fetched
    it."""
    began = time.perf_counter()
    # One store whatever path names it: a symlink is followed here, once, so the lock, the rebuild beside the store
    # and the swap are all the real store's (a swap through the link would replace the link, not the store).
    options = replace(options, out=str(Path(options.out).resolve()))
    check_device(options)
    executor = make_executor(options)
    if dataset is None:
        dataset = open_source(source)
        dataset.fetch()
        source = dataset.spec  # the spec pinned to the commit it opened
    info = dataset.info
    if info.num_frames == 0:
        raise BadInputError(f"dataset {info.root} has no frames")
    dataset.check_files()  # before the store is touched
    summary = ExtractSummary(store=str(options.out))
    with StoreLock(options.out):
        prepared = [_extract_array(executor, source, teacher, options, dataset, summary, began)]
        for name, provenance in prepared[0].stale.items():
            if summary.shards_failed:
                break
            log.warning("extract: the dataset of store %s changed: rebuilding its %s array too", options.out, name)
            other = spec_from_provenance(provenance.teacher.to_dict())
            layout = provenance.layout
            # Rebuilt as it was stored: its sharding, codec and encoding, whatever this run asked of its own array.
            dtype = layout.dtype if layout.dtype in layout.kind.encodings else ExtractOptions.target_dtype
            other_options = replace(options, frames_per_shard=layout.frames_per_shard, compressor=layout.compressor,
                                    target_dtype=dtype)
            prepared.append(_extract_array(executor, source, other, other_options, dataset, summary, began))
            summary.rebuilt_arrays.append(name)
        _finish(prepared, summary, options.publish and not summary.shards_failed)
    summary.seconds = round(time.perf_counter() - began, 3)
    summary.frames_per_second = round(summary.frames / max(summary.seconds, 1e-9), 2)
    if options.summary_path:
        _write_summary(Path(options.summary_path), summary)
    if summary.shards_failed:
        raise ExtractFailed(summary)
    return summary


def _written(book: ShardBook, layout: StoreLayout) -> dict[str, dict[int, tuple[int, int]]]:
    """The rows each shard recorded in ``book`` covers, per camera of ``layout``."""
    return {camera: {shard: (r.start, r.stop) for shard, r in book.records(camera).items()}
            for camera in layout.cameras if camera in book.cameras}  # fmt: skip


def _written_before(path: str, array: str, layout: StoreLayout) -> dict[str, dict[int, tuple[int, int]]]:
    """What the store at ``path`` holds of ``array`` before this run touches it; nothing where it cannot be opened
    yet (a swap a crash cut short, finished by ``prepare_store``; a damaged store, refused by it)."""
    try:
        existing = open_existing_store(path, array=array)
    except FeatcacheError:
        return {}
    return {} if existing is None else _written(existing.book, layout)


def _check_episodes(dataset: FrameSource, layout: StoreLayout,
                    written: dict[str, dict[int, tuple[int, int]]]) -> list[ShardUnit]:  # fmt: skip
    """The shards left to compute; each episode they read holds the rows its metadata says (checked once per
    process), before any shard is computed."""
    units = plan_units(layout, written)
    for episode in sorted({s.episode.index for u in units for s in segments(dataset.info.episodes, u.first_new, u.stop)}):
        dataset.check_episode(episode)
    return units


def _extract_array(executor: Executor, source: SourceSpec, teacher: TeacherRecipe, options: ExtractOptions,
                   dataset: FrameSource, summary: ExtractSummary, began: float) -> PreparedStore:  # fmt: skip
    """Prepare ``teacher``'s array of the store and compute its shards left, adding to ``summary``."""
    info = dataset.info
    teacher = teacher.for_device(options.device)
    teacher.check_frames(info.frame_shapes)
    layout = store_layout(info, teacher, options)
    summary.frames_total += layout.num_frames * len(layout.cameras)
    if not summary.array:  # the run's own array, not one it rebuilds with it
        summary.array, summary.teacher = teacher.array, teacher.provenance()["name"]
        summary.cameras, summary.dataset_frames = list(layout.cameras), layout.num_frames
    # Before the store is created, added to, grown or rebuilt: a plan the dataset refuses leaves nothing behind.
    _check_episodes(dataset, layout, {} if options.overwrite else _written_before(options.out, teacher.array, layout))
    prepared = prepare_store(
        options.out, wanted_provenance(info, teacher, layout), info.frame_indices(), info.fingerprint_of,
        rebuild=options.overwrite, rebuild_identical=options.rebuild_identical,
        content_changed=content_check(info, recorded_sources, DATASET_FILES, update_cache=True),
    )  # fmt: skip
    if summary.grew_from_frames is None:
        summary.grew_from_frames = prepared.grew_from_frames
    summary.written_to = str(prepared.path)
    damaged = prepared.writer.forget_damaged()
    if damaged:
        log.warning("extract: recomputing shards whose bytes no longer match their records: %s", damaged)
    for camera, shards in damaged.items():
        summary.recomputed_damaged[camera] = sorted({*summary.recomputed_damaged.get(camera, []), *shards})
    units = _check_episodes(dataset, layout, _written(prepared.writer.book, layout))  # and those of damaged shards
    summary.shards_skipped += layout.num_shards * len(layout.cameras) - len(units)
    job = ExtractJob(
        source=source,
        dataset_fingerprint=info.fingerprint,
        teacher=teacher,
        store=str(prepared.path.resolve()),
        batch_size=options.batch_size,
        device=options.device,
        torch_threads=executor.torch_threads() if isinstance(executor, DaskExecutor) else None,
        on_error=options.on_error,
    )
    log.info("extract: %s: %d shards to compute, %d already done, store %s", teacher.array, len(units),
             layout.num_shards * len(layout.cameras) - len(units), options.out)  # fmt: skip
    writer = prepared.writer
    # Where the encoding's state is fixed by a camera's first shard (int8's quantiser), that shard runs first, alone.
    firsts = {}
    for unit in units:
        firsts.setdefault(unit.camera, unit)
    first = [unit for camera, unit in firsts.items() if writer.awaits_first_shard(camera)]
    for batch in (first, [unit for unit in units if unit not in first]):
        if batch and summary.shards_failed == 0:
            _execute(executor, job, writer.book, batch, summary, options.progress, began)
    return prepared


def _execute(executor: Executor, job: ExtractJob, book: ShardBook, units, summary: ExtractSummary,
             progress: bool | None, began: float):  # fmt: skip
    show_bar = sys.stderr.isatty() if progress is None else progress
    last_log = time.perf_counter()
    stop_early = lambda: summary.shards_failed > 0  # noqa: E731 - fail fast: start nothing new after a failure
    order = {(unit.camera, unit.shard): position for position, unit in enumerate(units)}
    failed: list[tuple[int, str]] = []
    from featcache.runner.task import run_unit  # torch and the teacher: only where tasks run

    with tqdm(total=sum(u.frames for u in units), unit="frame", disable=not show_bar, dynamic_ncols=True) as bar:
        for unit, outcome in executor.run(run_unit, job, units, stop_early):
            if isinstance(outcome, ShardReceipt) and not _recorded(book, unit, outcome):
                outcome = StoreError(f"reported written ({outcome.checksum[:19]}…), but the store holds no such record")
            if isinstance(outcome, ShardReceipt):
                summary.shards_done += 1
                summary.frames += outcome.frames
                bar.update(outcome.frames)
            else:
                summary.shards_failed += 1
                kind = "" if isinstance(outcome, FeatcacheError) else f"{type(outcome).__name__}: "
                failed.append((order[unit.camera, unit.shard], f"shard {unit.shard} of {unit.camera}: {kind}{outcome}"))
            now = time.perf_counter()
            if not show_bar and now - last_log >= LOG_EVERY_S:
                last_log = now
                rate = summary.frames / max(now - began, 1e-9)
                log.info("extract: %d/%d shards, %.1f frames/s", summary.shards_done, len(units), rate)
    # Tasks finish in any order; failures are reported in store order, so the first one named is the same every time.
    summary.failures += [message for _, message in sorted(failed)]


def _recorded(book: ShardBook, unit, receipt: ShardReceipt) -> bool:
    """Whether the shard a task reports written is recorded in this run's store with the bytes it reports: a result
    that is not this run's (a task of another run on a shared scheduler) is never counted."""
    record = book.record(unit.camera, unit.shard)
    return record is not None and record.checksum == receipt.checksum


def _finish(prepared: list[PreparedStore], summary: ExtractSummary, publish: bool) -> None:
    """Merge every quarantined episode the shard records name into each array's list (never dropping one); publish
    the arrays once all are complete, and swap a complete replacement into place."""
    for position, array in enumerate(prepared):
        writer = array.writer
        recorded = [
            QuarantineEntry(camera, int(q["episode"]), q["error"])
            for camera in writer.layout.cameras
            for record in writer.book.complete_records(camera).values()
            for q in record.quarantined
        ]
        merged = writer.add_quarantine(recorded)
        if position == 0:  # the array asked for; the others' are in their provenance
            summary.quarantined = [asdict(q) for q in merged]
    # Told before a swap: the writers' view is of the replacement's folder, which the swap moves away.
    summary.complete = all(array.writer.book.layout_complete() for array in prepared)
    if publish and summary.complete:
        main = prepared[0]
        publish_and_swap([array.writer for array in prepared], main.final)
        summary.published = True
        summary.written_to = str(main.final)


def _write_summary(path: Path, summary: ExtractSummary) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(summary.to_dict(), indent=2) + "\n")
    except OSError as err:
        raise StoreError(f"cannot write summary {path}: {err.strerror or err}") from err

