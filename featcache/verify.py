"""``featcache verify``: every shard of an array recorded, its bytes matching the record, its rows valid (as the
array's kind defines it: features finite, codes written) outside quarantined episodes; optionally a few random frames recomputed with the teacher and
compared."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from featcache.arrays import FEATURES
from featcache.errors import DatasetChangedError, StoreError
from featcache.store import FeatureStore, ShardRecord, open_store

__all__ = ["VerifyReport", "verify_store"]


@dataclass
class VerifyReport:
    store: str
    array: str = FEATURES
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


def verify_store(
    path: str | Path,
    recompute: int = 0,
    seed: int = 0,
    device: str = "cpu",
    shards: Mapping[str, Iterable[int]] | None = None,
    root: str | None = None,
    array: str = FEATURES,
) -> VerifyReport:
    """Check one array of a store; ``shards`` limits the checks (and the recomputed frames) to some shards, say those
    not yet verified. ``root``: the dataset's folder for ``recompute``, where it moved since the store was made."""
    store = open_store(path, array=array)
    report = VerifyReport(store=str(path), array=array)
    layout = store.layout
    episode_of_row = store.episode_index()
    left_out = {(q.camera, q.episode) for q in store.quarantine}
    for camera in store.cameras:
        done = store.complete_records(camera)
        missing = [s for s in range(layout.num_shards) if s not in done]
        if missing:
            report.problems.append(f"camera {camera}: {len(missing)} of {layout.num_shards} shards not written")
        chosen = sorted(done) if shards is None else sorted(set(shards.get(camera, ())) & set(done))
        for shard in chosen:
            report.shards_checked += 1
            try:
                record, rows = store.recorded_rows(camera, shard)
            except StoreError as err:
                report.problems.append(str(err))
                report.damaged.setdefault(camera, []).append(shard)
                continue
            start, stop = record.start, record.stop
            quarantined = {q["episode"] for q in record.quarantined} | {e for c, e in left_out if c == camera}
            expected = ~np.isin(episode_of_row[start:stop], list(quarantined))
            bad = layout.kind.invalid_rows(rows) & expected
            if bad.any():
                report.problems.append(
                    f"camera {camera}: shard {shard} of {layout.array} holds {layout.kind.invalid} at frames "
                    f"{(start + np.flatnonzero(bad)).tolist()[:8]}"
                )
                continue
            report.passed.append(record)
    if recompute and not report.problems and report.passed:
        _recompute(store, report, recompute, seed, device, root)
    return report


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
    rng = np.random.default_rng(seed)
    quarantined = {(q.camera, q.episode) for q in store.quarantine}
    episode_of_row = store.episode_index()
    worst = 0.0
    for _ in range(count):
        record = report.passed[int(rng.integers(len(report.passed)))]
        camera, frame = record.camera, int(rng.integers(record.start, record.stop))
        if (camera, int(episode_of_row[frame])) in quarantined:
            continue
        inputs = teacher_spec.decode(source, camera, frame, frame + 1)
        fresh = teacher_spec.compute(teacher, inputs, 1, np.array([frame]), camera)[0]
        # From the verified shard bytes: rows of a store not yet published are checked before readers may see them.
        _, rows = store.recorded_rows(camera, record.shard)
        error = store.layout.kind.difference(fresh, rows[frame - record.start])
        worst = max(worst, error)
        if error > store.layout.kind.recompute_tolerance:
            report.problems.append(f"camera {camera}: frame {frame} differs from a recomputation (relative error {error:.3g})")
        report.recomputed += 1
    report.recompute_max_error = worst
