"""``featcache verify``: every shard of an array recorded, its bytes matching the record, its rows valid (as the
array's kind defines it: features finite, codes written) outside quarantined episodes; optionally a few random
frames recomputed with the teacher and compared. The shard checks are tasks (``check_shard``), run in threads here
or on the extraction's cluster (``featcache run``)."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from featcache.errors import BadInputError, DatasetChangedError, StoreError
from featcache.runner.executors import Executor, InProcess
from featcache.runner.plan import ShardUnit
from featcache.spec import fingerprint
from featcache.store import FeatureStore, ShardRecord, open_store
from featcache.store.records import MAX_RECOMPUTE_FRAMES

__all__ = ["ShardCheck", "VerifyJob", "VerifyReport", "check_recompute", "check_shard", "verify_store"]

log = logging.getLogger("featcache")

_THREADS = 4  # shard checks at once in this process: hashing releases the GIL, reading waits on the disk


@dataclass
class VerifyReport:
    store: str
    array: str
    shards_checked: int = 0
    problems: list[str] = field(default_factory=list)
    recomputed: int = 0
    recompute_max_error: float | None = None
    # Shards whose bytes do not match their record, per camera: a run forgets and recomputes them.
    damaged: dict[str, list[int]] = field(default_factory=dict)
    # Records of the shards that passed every byte-level check.
    passed: list[ShardRecord] = field(default_factory=list, repr=False)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if k != "passed"} | {"ok": self.ok}


@dataclass(frozen=True)
class VerifyJob:
    """What every shard check needs: the store, and which state of its array (a digest of the array's provenance:
    a grown, quarantined or rebuilt array is another one, opened afresh by the processes that check it)."""

    store: str
    array: str
    provenance: str


@dataclass(frozen=True)
class ShardCheck:
    camera: str
    shard: int
    record: ShardRecord | None  # the shard's record, where every check passed
    problem: str | None = None
    damaged: bool = False  # its bytes do not match its record


def check_recompute(frames: int, where: str = "--recompute") -> None:
    """Refuse, naming ``where``, a number of frames to recompute that is not a whole number up to
    ``MAX_RECOMPUTE_FRAMES`` (each is a teacher forward pass made while the store's lock is held)."""
    if isinstance(frames, bool) or not isinstance(frames, int) or not 0 <= frames <= MAX_RECOMPUTE_FRAMES:
        raise BadInputError(f"{where} must be a whole number of frames, at most {MAX_RECOMPUTE_FRAMES}, got {frames!r}")


@lru_cache(maxsize=4)
def _opened(job: VerifyJob) -> FeatureStore:
    return open_store(job.store, array=job.array)


def check_shard(job: VerifyJob, unit: ShardUnit) -> ShardCheck:
    """One shard's checks, wherever it runs (a task of ``featcache.runner.executors``): its bytes against its
    record, then its rows valid (as the array's kind defines it) outside the episodes quarantined on its camera."""
    store = _opened(job)
    camera, shard = unit.camera, unit.shard
    try:
        record, rows = store.recorded_rows(camera, shard)
    except StoreError as err:
        return ShardCheck(camera, shard, None, str(err), damaged=True)
    start, stop = record.start, record.stop
    quarantined = {q["episode"] for q in record.quarantined} | {q.episode for q in store.quarantine if q.camera == camera}
    expected = ~np.isin(store.episode_index(camera, start, stop), list(quarantined))
    encoding, array = store.layout.encoding, store.layout.array
    bad = encoding.invalid_rows(rows) & expected
    if bad.any():
        return ShardCheck(camera, shard, None, f"camera {camera}: shard {shard} of {array} holds "
                          f"{encoding.invalid} at frames {(start + np.flatnonzero(bad)).tolist()[:8]}")  # fmt: skip
    if not encoding.stores_rows_as_served and expected.any():
        # The rows as a reader is served them: valid codes may still decode to Inf (a scale or a state out of range).
        decoded = encoding.decode(rows[expected], store.book.encoding_state(camera))
        nonfinite = ~np.isfinite(decoded.reshape(len(decoded), -1)).all(axis=1)
        if nonfinite.any():
            frames = (start + np.flatnonzero(expected)[nonfinite]).tolist()
            return ShardCheck(camera, shard, None, f"camera {camera}: shard {shard} of {array} decodes to non-finite "
                              f"rows at frames {frames[:8]} (its codes, scales or {encoding.state_name} are damaged)")  # fmt: skip
    return ShardCheck(camera, shard, record)


def verify_store(
    path: str | Path,
    recompute: int = 0,
    seed: int = 0,
    device: str = "cpu",
    shards: Mapping[str, Iterable[int]] | None = None,
    root: str | None = None,
    *,
    array: str,
    executor: Executor | None = None,
    content: bool = False,
) -> VerifyReport:
    """Check one array of a store; ``shards`` limits the checks (and the recomputed frames) to some shards, say those
    not yet verified. ``root``: the dataset's folder for ``recompute``, where it moved since the store was made.
    ``executor``: where the shard checks run (``featcache run`` uses the extraction's cluster); default: threads of
    this process. At most ``recompute`` distinct frames are recomputed (fewer where the shards hold fewer:
    ``VerifyReport.recomputed`` says how many). ``content``: also re-hash every dataset file the array's rows were
    decoded from, whatever its size and mtime say (extract's and run's check trusts a file whose both are
    unchanged)."""
    check_recompute(recompute)
    store = open_store(path, array=array)
    report = VerifyReport(store=str(path), array=array)
    layout = store.layout
    units = []
    for camera in store.cameras:
        done = store.book.complete_records(camera)
        missing = [s for s in range(layout.num_shards) if s not in done]
        if missing:
            report.problems.append(f"camera {camera}: {len(missing)} of {layout.num_shards} shards not written")
        chosen = sorted(done) if shards is None else sorted(set(shards.get(camera, ())) & set(done))
        units += [ShardUnit(camera, shard, done[shard].start, done[shard].stop, array=array) for shard in chosen]
    job = VerifyJob(str(Path(path).resolve()), array, fingerprint(store.provenance.to_dict()))
    order = {(unit.camera, unit.shard): position for position, unit in enumerate(units)}
    checks: list[ShardCheck] = []
    log.info("verify: %s: %s array, %d shards to check", path, array, len(units))
    for unit, outcome in (executor or InProcess(_THREADS)).run(check_shard, job, units, lambda: False):
        if isinstance(outcome, Exception):  # the task itself failed (a lost worker, a bug): the shard is unchecked
            outcome = ShardCheck(unit.camera, unit.shard, None, f"shard {unit.shard} of {unit.camera}: not checked "
                                 f"({type(outcome).__name__}: {outcome})")  # fmt: skip
        checks.append(outcome)
        log.info("verify: %s array: shard %d of %s %s (%d of %d)", array, unit.shard, unit.camera,
                 "passed" if outcome.problem is None else "FAILED", len(checks), len(units))  # fmt: skip
    for check in sorted(checks, key=lambda c: order[c.camera, c.shard]):  # store order, whatever finished first
        report.shards_checked += 1
        if check.problem is not None:
            report.problems.append(check.problem)
            if check.damaged:
                report.damaged.setdefault(check.camera, []).append(check.shard)
        else:
            report.passed.append(check.record)
    if content:
        _check_content(store, report, root)
    if recompute and not report.problems and report.passed:
        _recompute(store, report, recompute, seed, device, root)
    return report


def _check_content(store: FeatureStore, report: VerifyReport, root: str | None) -> None:
    from featcache.sources import SourceSpec, open_source
    from featcache.sources.content import changed_episodes, changed_units

    recorded: dict[str, set[tuple]] = {}
    for camera in store.cameras:
        for record in store.book.records(camera).values():
            for unit, entry in record.sources.items():
                recorded.setdefault(unit, set()).add(tuple(entry))
    info = open_source(SourceSpec.from_provenance(store.provenance.dataset, root)).info
    log.info("verify: %s array: re-hashing the %d dataset files its rows were decoded from", store.layout.array,
             len(recorded))  # fmt: skip
    changed = changed_episodes(info, changed_units(info.root, recorded, info.unit_files, full=True), len(info.episodes))
    if changed is not None:
        report.problems.append(f"dataset {info.root}: {changed} since store {store.path} was made from it (every "
                               "recorded file re-hashed); recompute the store with --overwrite (featcache extract) "
                               "or --rebuild (featcache run)")  # fmt: skip


def _recompute(store: FeatureStore, report: VerifyReport, count: int, seed: int, device: str, root: str | None) -> None:
    # Imported here: verifying checksums needs neither torch nor the dataset.
    from featcache.sources import SourceSpec, open_source
    from featcache.teachers.registry import spec_from_provenance

    provenance = store.provenance
    teacher_spec = spec_from_provenance(provenance.teacher.to_dict())
    dataset = provenance.dataset
    source = open_source(SourceSpec.from_provenance(dataset, root))
    if source.info.fingerprint_of(dataset.num_episodes) != dataset.fingerprint:
        raise DatasetChangedError(
            f"dataset {source.root} is not the one store {store.path} was made from (its fingerprint differs); "
            "cannot recompute (give the dataset's folder with --root)"
        )
    teacher = teacher_spec.build(device)
    # Distinct frames, at most every frame of the checked shards outside quarantined episodes, in store order, each
    # shard's rows read (and its bytes checked again) once.
    quarantined = {(q.camera, q.episode) for q in store.quarantine}
    candidates = []
    for position, record in enumerate(report.passed):
        frames = np.arange(record.start, record.stop)
        episodes = store.episode_index(record.camera, record.start, record.stop)
        left_out = [episode for camera, episode in quarantined if camera == record.camera]
        frames = frames[~np.isin(episodes, left_out)]
        candidates.append(np.stack([np.full(len(frames), position), frames], axis=1))
    candidates = np.concatenate(candidates) if candidates else np.empty((0, 2), dtype=np.int64)
    rng = np.random.default_rng(seed)
    chosen = candidates[np.sort(rng.choice(len(candidates), size=min(count, len(candidates)), replace=False))]
    encoding = store.layout.encoding
    worst = 0.0
    for position in np.unique(chosen[:, 0]).tolist():
        record = report.passed[position]
        camera, state = record.camera, store.book.encoding_state(record.camera)
        # From the verified shard bytes: rows of a store not yet published are checked before readers may see them.
        _, rows = store.recorded_rows(camera, record.shard)
        for frame in chosen[chosen[:, 0] == position, 1].tolist():
            inputs = teacher_spec.decode(source, camera, frame, frame + 1)
            fresh = teacher_spec.compute(teacher, inputs, 1, np.array([frame]), camera)[0]
            # Both as a reader is served them: the recomputation encoded as the store encodes it, then decoded. For
            # int8, 0 where the bytes are equal, and otherwise the codes a recomputation on another device rounded
            # the other way, measured as features.
            fresh = encoding.decode(encoding.encode(fresh[None], state), state)[0]
            stored = encoding.decode(rows[frame - record.start][None], state)[0]
            error = store.layout.kind.difference(fresh, stored)
            worst = max(worst, error)
            if error > store.layout.kind.recompute_tolerance:
                report.problems.append(f"camera {camera}: frame {frame} differs from a recomputation (relative error "
                                       f"{error:.3g})")  # fmt: skip
            report.recomputed += 1
            log.info("verify: %s array: frame %d of %s recomputed, relative error %.3g (%d of %d)",
                     store.layout.array, frame, camera, error, report.recomputed, len(chosen))  # fmt: skip
    report.recompute_max_error = worst
