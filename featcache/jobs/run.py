"""``featcache run SPEC``: extract → verify → publish, under the store's lock, for schedulers.

"Verified" is recorded state: each shard's verification record names the bytes it vouches for. A run publishes only
when every shard has a verification record at the spec's level, whichever run wrote the shard.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from featcache.errors import BadInputError, FeatcacheError, LockHeldError, StoreMismatchError
from featcache.jobs.spec import JobSpec
from featcache.runner import ExtractFailed, extract
from featcache.runner.run import check_device, make_executor, store_layout, wanted_provenance
from featcache.sources import open_source
from featcache.sources.content import content_check
from featcache.store import (
    Action,
    StoreLock,
    StoreWriter,
    open_existing_store,
    plan_store,
    publish_and_swap,
    recorded_sources,
    survey_store,
)
from featcache.store.layout import DATASET_FILES
from featcache.teachers.registry import resolve_teacher
from featcache.verify import check_recompute, verify_store

__all__ = ["JobResult", "JobFailed", "run_job", "EXIT_CODES", "status_of"]

log = logging.getLogger("featcache")

# What a scheduler sees. Success and nothing-to-do both exit 0; the summary's "status" tells them apart.
EXIT_CODES = {"updated": 0, "up-to-date": 0, "error": 1, "bad-input": 2, "partial-failure": 3, "lock-held": 75}


def status_of(error: FeatcacheError) -> str:
    """The status a failed run reports: the one whose exit code the error carries."""
    if isinstance(error, LockHeldError):
        return "lock-held"
    return {2: "bad-input", 3: "partial-failure"}.get(error.exit_code, "error")


@dataclass
class JobResult:
    spec: str
    store: str
    status: str = "updated"
    seconds: float = 0.0
    extract: dict[str, Any] | None = None
    verify: dict[str, Any] | None = None
    recomputed_damaged: dict[str, list[int]] = field(default_factory=dict)
    published: dict[str, Any] | None = None
    took_over_lock_of: dict[str, Any] | None = None
    problems: list[str] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        return EXIT_CODES[self.status]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self) | {"exit_code": self.exit_code}


class JobFailed(FeatcacheError):
    """The job ran but did not publish: some shards failed, or verification found a problem."""

    exit_code = EXIT_CODES["partial-failure"]

    def __init__(self, result: JobResult) -> None:
        self.result = result
        super().__init__(result.problems[0] if result.problems else "job failed")


def run_job(spec: JobSpec, rebuild: bool = False, progress: bool | None = None) -> JobResult:
    """Bring the store of ``spec`` up to date with its dataset. Raises ``LockHeldError`` where another process
    writes it, ``StoreMismatchError`` where the spec's teacher or layout is not the store's (unless ``rebuild``),
    ``JobFailed`` (nothing new published; every finished shard kept) where shards or verification fail."""
    began = time.perf_counter()
    result = JobResult(spec=spec.path, store=spec.store)
    check_device(spec.extract, '[cluster] device = "{}"')
    check_recompute(spec.verify.recompute_frames, f"{spec.path}: verify.recompute")
    teacher = resolve_teacher(spec.source.teacher_defaults(spec.teacher)).for_device(spec.extract.device)
    source = spec.source.resolve()
    options = replace(spec.extract, overwrite=rebuild, rebuild_identical=rebuild, progress=progress, publish=False)
    with StoreLock(spec.store) as lock:
        result.took_over_lock_of = lock.took_over
        dataset = open_source(source)
        source, info = dataset.spec, dataset.info  # pinned to the commit it opened
        if info.num_frames == 0:
            raise BadInputError(f"dataset {info.root} has no frames")
        wanted = wanted_provenance(info, teacher, store_layout(info, teacher, options))
        changed = content_check(info, recorded_sources, DATASET_FILES, update_cache=True)
        found = survey_store(spec.store, wanted, info.fingerprint_of, changed, rebuild=rebuild,
                             verify_level=spec.verify.level)  # fmt: skip
        if not rebuild and found.array is not None and found.array.differences:
            raise StoreMismatchError(
                f"store {spec.store} was made with other settings than {spec.path} asks for "
                f"({'; '.join(found.array.differences)}); run with --rebuild to recompute it"
            )
        if plan_store(found, rebuild=rebuild, rebuild_identical=rebuild).action is Action.NOTHING:
            result.status = "up-to-date"
            log.info("run: store %s is up to date with its dataset and verified; nothing to do", spec.store)
        else:
            dataset.fetch()
            _update(spec, source, teacher, options, dataset, result)
    result.seconds = round(time.perf_counter() - began, 3)
    if result.problems:
        result.status = "partial-failure"
        raise JobFailed(result)
    return result


def _extract(source, teacher, options, dataset, result: JobResult) -> tuple[Path, list[str]] | None:
    """The folder the shards went to, and the arrays written there (the spec's, and any other array of the store
    that a rebuild recomputed)."""
    try:
        summary = extract(source, teacher, options, dataset=dataset)
    except ExtractFailed as err:
        result.extract = err.summary.to_dict()
        result.problems = list(err.summary.failures)
        return None
    result.extract = summary.to_dict()
    for camera, shards in summary.recomputed_damaged.items():  # found by extract's own check of the records
        result.recomputed_damaged[camera] = sorted({*result.recomputed_damaged.get(camera, []), *shards})
    return Path(summary.written_to), [teacher.array, *summary.rebuilt_arrays]


def _update(spec: JobSpec, source, teacher, options, dataset, result: JobResult) -> None:
    extracted = _extract(source, teacher, options, dataset, result)
    if extracted is None:
        return
    target, arrays = extracted
    reports = {array: _verify(spec, target, array) for array in arrays}
    damaged = {array: report.damaged for array, report in reports.items() if report and report.damaged}
    if damaged and all(sum(map(len, report.damaged.values())) == len(report.problems) for report in
                       (reports[array] for array in damaged)):  # fmt: skip
        # Shards whose bytes no longer match their records: forget them, compute them again, verify again.
        for array, shards_of in damaged.items():
            writer = StoreWriter(target, array=array)
            for camera, shards in shards_of.items():
                for shard in shards:
                    writer.invalidate(camera, shard)
                result.recomputed_damaged[camera] = sorted({*result.recomputed_damaged.get(camera, []), *shards})
        log.warning("run: recomputing shards whose bytes fail their checksums: %s", damaged)
        if _extract(source, teacher, replace(options, overwrite=target != Path(spec.store)), dataset, result) is None:
            return
        reports = {array: _verify(spec, target, array) for array in arrays}
    first = reports[arrays[0]]  # the spec's array's; the others' problems are reported with it
    result.verify = first.to_dict() if first is not None else None
    problems = [problem for report in reports.values() if report is not None for problem in report.problems]
    if problems:
        result.problems = problems
        return
    published = publish_and_swap([StoreWriter(target, array=array) for array in arrays], spec.store)
    result.published = asdict(published[0])
    log.info("run: published %s: %d frames", Path(spec.store), result.published["num_frames"])


def _verify(spec: JobSpec, target: Path, array: str):
    """Verify every shard of ``target``'s ``array`` without a verification record at the spec's level; record
    those that pass."""
    level = spec.verify.level
    if level == "none":
        return None
    todo = open_existing_store(target, array=array).book.unverified(level)
    # On the cluster the extraction used (or in this process's threads), shard by shard, like the extraction.
    report = verify_store(target, recompute=spec.verify.recompute_frames, device=spec.extract.device, shards=todo,
                          array=array, executor=make_executor(spec.extract))  # fmt: skip
    if report.ok:
        writer = StoreWriter(target, array=array)
        for record in report.passed:
            writer.mark_verified(record, level)
    return report

