"""Extraction end to end: every row is the teacher on that frame; reruns and resumes compute nothing twice."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from featcache.errors import BadInputError, StoreMismatchError
from featcache.runner import ExtractOptions, extract
from featcache.sources import SourceSpec
from featcache.store import open_store
from featcache.teachers.registry import build_teacher, resolve_teacher
from tests.helpers import lerobot_frames, lock_held_elsewhere, stop_after

CAMERAS = ("observation.images.top", "observation.images.wrist")


def run(dataset: Path, teacher, out: Path, **options):
    return extract(SourceSpec(root=str(dataset)), teacher, ExtractOptions(out=str(out), **({"frames_per_shard": 4} | options)))


def shard_bytes(store_path: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(store_path)): p.read_bytes()
        for p in sorted(store_path.glob("*/features/c/**/*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def reference_store(sample_dataset, tiny_teacher, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("stores") / "reference.zarr"
    summary = run(sample_dataset, tiny_teacher, out, batch_size=3)
    assert summary.complete and summary.shards_done == 10 and summary.frames == 38
    return out


def test_every_row_is_the_teacher_on_that_frame_decoded_independently(sample_dataset, tmp_path):
    teacher_spec = resolve_teacher("vggt-tiny", random_init=True, seed=2, grid=(4, 4), window=2)
    out = tmp_path / "windowed.zarr"
    run(sample_dataset, teacher_spec, out, batch_size=5)
    store = open_store(out)
    teacher = build_teacher(teacher_spec)
    episode_index, frame_index = store.episode_index(), store.frame_index()
    for camera in CAMERAS:
        frames = lerobot_frames(sample_dataset, camera, list(range(19)))
        previous = [i if frame_index[i] == 0 else i - 1 for i in range(19)]
        expected = teacher.targets(np.stack([frames[previous], frames], axis=1)).numpy()
        stored = store.targets(camera, range(19)).astype(np.float32)
        np.testing.assert_allclose(stored, expected, rtol=2e-3, atol=2e-3)
    assert episode_index.tolist()[:6] == [0, 0, 0, 0, 0, 1]


def test_provenance_records_teacher_dataset_and_layout(reference_store, tiny_teacher):
    provenance = open_store(reference_store).provenance
    assert provenance.format_version == 3 and len(provenance.store_id) == 32
    assert provenance.teacher.name == "vggt-tiny"
    assert provenance.teacher.real_teacher is False and provenance.teacher.random_init_seed == 1
    assert provenance.teacher.params["grid"] == [4, 4] and provenance.teacher.params["layer"] == -1
    assert provenance.dataset.fingerprint.startswith("sha256:")
    assert provenance.dataset.num_frames == 19
    assert provenance.cameras == CAMERAS
    assert {"featcache", "torch", "zarr", "lerobot"} <= set(provenance.software)
    assert provenance.created_at and provenance.layout.dtype == "float16"


def test_a_rerun_computes_nothing(reference_store, sample_dataset, tiny_teacher):
    before = shard_bytes(reference_store)
    summary = run(sample_dataset, tiny_teacher, reference_store)
    assert (summary.shards_done, summary.shards_skipped, summary.frames) == (0, 10, 0)
    assert shard_bytes(reference_store) == before


def test_a_stopped_run_resumes_to_the_same_arrays(reference_store, sample_dataset, tiny_teacher, tmp_path, monkeypatch):
    stop_after(monkeypatch, 3)
    out = tmp_path / "resumed.zarr"
    with pytest.raises(KeyboardInterrupt):
        run(sample_dataset, tiny_teacher, out)
    assert open_store(out).completeness().shards_done == 3
    monkeypatch.undo()
    summary = run(sample_dataset, tiny_teacher, out)
    assert (summary.shards_done, summary.shards_skipped) == (7, 3)
    assert shard_bytes(out) == shard_bytes(reference_store)


def test_a_local_cluster_of_two_workers_makes_the_same_store(reference_store, sample_dataset, tiny_teacher, tmp_path):
    out = tmp_path / "cluster.zarr"
    summary = run(sample_dataset, tiny_teacher, out, workers=2)
    assert summary.complete and summary.shards_done == 10
    assert shard_bytes(out) == shard_bytes(reference_store)


def test_another_teacher_setting_is_refused_naming_the_field(reference_store, sample_dataset):
    other = resolve_teacher("vggt-tiny", random_init=True, seed=1, grid=(4, 4), layer=0)
    with pytest.raises(StoreMismatchError, match=r"teacher\.layer: store has -1, asked for 0"):
        run(sample_dataset, other, reference_store)


def test_another_dataset_is_refused_naming_the_field(reference_store, tmp_path, tiny_teacher):
    from featcache.sample import write_sample_dataset

    other = write_sample_dataset(tmp_path / "sample", lengths=[5, 3, 7, 4], image_size=(64, 80), seed=9,
                                 cameras={"observation.images.top": "video", "observation.images.wrist": "image"})
    with pytest.raises(StoreMismatchError, match=r"its first 4 episodes are no longer those store .* was made from"):
        run(other, tiny_teacher, reference_store)


def test_summary_file_is_written(sample_dataset, tiny_teacher, tmp_path):
    import json

    summary_path = tmp_path / "summary.json"
    run(sample_dataset, tiny_teacher, tmp_path / "s.zarr", summary_path=str(summary_path), batch_size=16)
    written = json.loads(summary_path.read_text())
    assert written["frames"] == 38 and written["shards_done"] == 10 and written["shards_failed"] == 0
    assert written["frames_per_second"] > 0 and written["complete"] is True


def test_overwrite_with_the_same_settings_resumes_instead_of_rebuilding(reference_store, sample_dataset, tiny_teacher,
                                                                         tmp_path):  # fmt: skip
    import shutil

    from featcache.store import rebuild_path

    out = Path(shutil.copytree(reference_store, tmp_path / "s.zarr"))
    before = shard_bytes(out)
    summary = run(sample_dataset, tiny_teacher, out, overwrite=True)
    assert (summary.shards_done, summary.written_to) == (0, str(out)) and not rebuild_path(out).exists()
    assert shard_bytes(out) == before


def test_overwrite_builds_beside_the_store_and_swaps_it_in(reference_store, sample_dataset, tmp_path, monkeypatch):
    import shutil

    from featcache.store import rebuild_path

    out = Path(shutil.copytree(reference_store, tmp_path / "s.zarr"))
    before = shard_bytes(out)
    other = resolve_teacher("vggt-tiny", random_init=True, seed=1, grid=(4, 4), layer=0)
    stop_after(monkeypatch, 4)
    with pytest.raises(KeyboardInterrupt):
        run(sample_dataset, other, out, overwrite=True)
    monkeypatch.undo()
    # Cut short: readers still have the old store, whole and published; the replacement waits beside it.
    assert shard_bytes(out) == before and open_store(out).is_complete
    assert open_store(rebuild_path(out)).completeness().shards_done == 4
    summary = run(sample_dataset, other, out, overwrite=True)
    assert (summary.shards_done, summary.shards_skipped) == (6, 4) and summary.published
    assert open_store(out).provenance.teacher.params["layer"] == 0 and not rebuild_path(out).exists()
    assert open_store(out).targets(CAMERAS[0], [3]).shape == (1, 16, 128)


def test_any_error_in_process_is_a_failed_shard_with_a_summary(sample_dataset, tiny_teacher, tmp_path, monkeypatch):
    import json

    from featcache.runner import ExtractFailed

    stop_after(monkeypatch, 2, RuntimeError("CUDA out of memory. Tried to allocate 2.00 GiB"))
    summary_path = tmp_path / "summary.json"
    with pytest.raises(ExtractFailed, match="RuntimeError: CUDA out of memory") as failed:
        run(sample_dataset, tiny_teacher, tmp_path / "s.zarr", summary_path=str(summary_path))
    assert failed.value.exit_code == 3
    written = json.loads(summary_path.read_text())
    assert written["shards_done"] == 2 and written["shards_failed"] == 1 and not written["published"]


def test_a_renamed_dataset_folder_is_the_same_dataset(reference_store, sample_dataset, tiny_teacher, tmp_path):
    import shutil

    out = Path(shutil.copytree(reference_store, tmp_path / "s.zarr"))
    moved = Path(shutil.copytree(sample_dataset, tmp_path / "renamed-folder"))
    summary = run(moved, tiny_teacher, out)
    assert summary.shards_done == 0
    dataset = open_store(out).provenance.dataset
    assert dataset.root == str(moved) and dataset.repo_id == "local/renamed-folder"


def test_a_second_writer_is_refused_and_touches_nothing(reference_store, sample_dataset, tiny_teacher, tmp_path):
    import shutil

    from featcache.errors import LockHeldError

    out = Path(shutil.copytree(reference_store, tmp_path / "s.zarr"))
    busy = out / "observation.images.top" / "features" / "c" / "0" / "0" / "0.4242.partial"
    busy.write_bytes(b"another writer's shard, half written")
    with lock_held_elsewhere(out) as holder:
        with pytest.raises(LockHeldError, match=f"pid {holder.pid} on ") as refused:
            run(sample_dataset, tiny_teacher, out, overwrite=True)
        assert refused.value.exit_code == 75
    assert busy.exists() and shard_bytes(out) != {}


def test_a_worker_takes_the_same_gpu_in_every_process():
    from featcache.runner.task import gpu_of_worker

    assert [gpu_of_worker(str(k), 4) for k in range(6)] == [0, 1, 2, 3, 0, 1]
    # A digest of the name, not Python's per-process salted hash(): this value is the same in every interpreter.
    assert gpu_of_worker("tcp://gpu-node-7:4711", 8) == 7 and gpu_of_worker("tcp://gpu-node-8:4711", 8) == 2


def test_non_finite_rows_are_named_by_their_frame_when_an_episode_was_skipped(sample_dataset, tmp_path):
    import torch

    from featcache.errors import NonFiniteTargetsError
    from featcache.teachers.vggt import teacher_targets

    class Overflowing:
        def prepare(self, windows):
            return windows

        def encode(self, windows):
            values = torch.ones(len(windows), 16, 128)
            values[1] = 1e6
            return values

    frames = np.array([4, 5, 9, 10])  # frames 6..8 (a quarantined episode) are not among them
    with pytest.raises(NonFiniteTargetsError, match=r"at frames \[5\]"):
        teacher_targets(Overflowing(), np.zeros((4, 1, 2, 2, 3), np.uint8), 8, frames, "cam")


def test_the_pipelined_run_makes_the_serial_runs_bytes(reference_store, sample_dataset, tiny_teacher, tmp_path):
    out = tmp_path / "serial.zarr"
    run(sample_dataset, tiny_teacher, out, threads_per_worker=1, batch_size=3)
    assert shard_bytes(out) == shard_bytes(reference_store)  # the reference ran with the default 3 task threads


def test_tasks_in_flight_stay_bounded_whatever_the_dataset_size(sample_dataset, tiny_teacher, tmp_path, monkeypatch):
    import threading

    import featcache.runner.task as tasks

    real, lock, state = tasks.run_unit, threading.Lock(), {"now": 0, "most": 0}

    def counted(job, unit):
        with lock:
            state["now"] += 1
            state["most"] = max(state["most"], state["now"])
        try:
            return real(job, unit)
        finally:
            with lock:
                state["now"] -= 1

    monkeypatch.setattr(tasks, "run_unit", counted)
    for shard_size in (8, 2):  # 6 shards, then 20: the bound does not move
        run(sample_dataset, tiny_teacher, tmp_path / f"s{shard_size}.zarr", threads_per_worker=2,
            frames_per_shard=shard_size)  # fmt: skip
        assert state["most"] == 2


def test_a_task_result_that_is_not_this_runs_shard_is_never_counted(sample_dataset, tiny_teacher, tmp_path,
                                                                     monkeypatch):  # fmt: skip
    """As a task of another run sharing a dask scheduler would: it returns a receipt, but wrote nothing here."""
    import featcache.runner.task as task
    from featcache.runner import ExtractFailed
    from featcache.runner.plan import ShardReceipt

    real = task.run_unit

    def someone_elses(job, unit):
        if unit.shard == 1:
            return ShardReceipt(unit.camera, unit.shard, unit.frames, 0.0, "sha256:" + "0" * 64, [])
        return real(job, unit)

    monkeypatch.setattr(task, "run_unit", someone_elses)
    with pytest.raises(ExtractFailed, match="reported written .* but the store holds no such record") as failed:
        run(sample_dataset, tiny_teacher, tmp_path / "s.zarr")
    summary = failed.value.summary
    assert summary.shards_failed >= 1 and not summary.published and not open_store(tmp_path / "s.zarr").is_complete


def test_a_joined_cluster_keeps_its_own_worker_failures_and_another_value_is_refused(
    reference_store, sample_dataset, tiny_teacher, tmp_path
):
    import dask
    from distributed import LocalCluster

    with dask.config.set({"distributed.scheduler.allowed-failures": 5}), LocalCluster(
        n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0"
    ) as cluster:
        with pytest.raises(BadInputError, match=f"worker_failures = 1, but the scheduler at {cluster.scheduler_address} "
                                                "allows 5 .*leave worker_failures unset"):  # fmt: skip
            run(sample_dataset, tiny_teacher, tmp_path / "refused.zarr", scheduler=cluster.scheduler_address,
                worker_failures=1)  # fmt: skip
        joined = tmp_path / "joined.zarr"
        run(sample_dataset, tiny_teacher, joined, scheduler=cluster.scheduler_address, worker_failures=5)
    assert shard_bytes(joined) == shard_bytes(reference_store)


def test_a_dataset_refused_by_its_plan_leaves_no_store_and_its_corrected_copy_extracts(tmp_path):
    """A v2.1 episodes.jsonl that disagrees with a parquet: refused before the store is created, so the corrected
    dataset then extracts without --overwrite."""
    import pyarrow.parquet as pq
    from click.testing import CliRunner

    from featcache.cli import main
    from tests.helpers import write_v2_dataset

    root = write_v2_dataset(tmp_path / "v21", "v2.1", [5, 7, 4], {"observation.images.top": "video"})
    data = root / "data" / "chunk-000" / "episode_000001.parquet"
    whole = pq.read_table(data)
    pq.write_table(whole.slice(0, 6), data)
    out = tmp_path / "s.zarr"
    args = ["extract", "--root", str(root), "--teacher", "vggt-tiny", "--random-init", "--grid", "4x4", "--out",
            str(out)]  # fmt: skip
    refused = CliRunner().invoke(main, args)
    assert refused.exit_code == 2 and "episode 1 has 6 rows" in refused.output, refused.output
    assert not out.exists()  # (its lock stays beside it, as after every run)
    pq.write_table(whole, data)
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert open_store(out).is_complete
