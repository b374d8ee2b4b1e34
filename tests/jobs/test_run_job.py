"""Scheduled jobs: idempotent, incremental, locked, and readers only ever see a published state."""

from __future__ import annotations

import itertools
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from featcache.cli import main
from featcache.errors import BadInputError, LockHeldError
from featcache.jobs import load_job_spec, run_job
from featcache.runner import ExtractOptions, extract
from featcache.sample import append_sample_episodes, write_sample_dataset
from featcache.sources import SourceSpec, open_source
from featcache.store import StoreLock, lock_path, open_store, rebuild_path
from featcache.teachers.registry import resolve_teacher
from tests.helpers import lock_held_elsewhere, rename_task, tiny_lam_config

REPO = Path(__file__).resolve().parents[2]
CAMERAS = {"observation.images.top": "video", "observation.images.wrist": "image"}


@pytest.fixture
def sample_dir(tmp_path, monkeypatch) -> Path:
    write_sample_dataset(tmp_path / "dataset", lengths=[5, 3, 6], cameras=CAMERAS, image_size=(48, 64))
    monkeypatch.setenv("FEATCACHE_SAMPLE_DIR", str(tmp_path))
    return tmp_path


def spec_file(sample_dir: Path, **overrides: str) -> Path:
    """pipelines/sample.toml with a small grid, shards of 4 frames and optional changes."""
    text = (REPO / "pipelines" / "sample.toml").read_text()
    text = text.replace("grid = [16, 16]", "grid = [4, 4]").replace("frames_per_shard = 64", "frames_per_shard = 4")
    for old, new in overrides.items():
        text = text.replace(old, new)
    path = sample_dir / "job.toml"
    path.write_text(text)
    return path


def invoke(*args: str):
    return CliRunner().invoke(main, ["--log-format", "json", *args], catch_exceptions=False)


def test_the_shipped_specs_parse(monkeypatch):
    for name in ("FEATCACHE_SAMPLE_DIR", "FEATCACHE_DATA", "VGGT_WEIGHTS", "DASK_SCHEDULER"):
        monkeypatch.setenv(name, "/data")
    for spec in ("sample", "bridge", "libero"):
        assert load_job_spec(REPO / "pipelines" / f"{spec}.toml").store.startswith("/data")


def test_a_spec_with_an_unset_variable_or_unknown_key_is_named(tmp_path, monkeypatch):
    monkeypatch.delenv("FEATCACHE_SAMPLE_DIR", raising=False)
    with pytest.raises(BadInputError, match=r"source\.root: environment variable FEATCACHE_SAMPLE_DIR is not set"):
        load_job_spec(REPO / "pipelines" / "sample.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text('[store]\npath = "s.zarr"\nshard_size = 3\n')
    with pytest.raises(BadInputError, match=r"unknown key store\.shard_size"):
        load_job_spec(bad)


def test_a_second_run_is_a_no_op(sample_dir):
    spec = load_job_spec(spec_file(sample_dir))
    first = run_job(spec)
    assert first.status == "updated" and first.exit_code == 0
    assert first.extract["frames"] == 28 and first.published["num_frames"] == 14
    assert first.verify["ok"] and first.verify["recomputed"] == 4
    second = run_job(spec)
    assert second.status == "up-to-date" and second.exit_code == 0 and second.extract is None


def test_a_run_with_nothing_to_do_imports_neither_torch_nor_lerobot(sample_dir):

    spec = spec_file(sample_dir)
    assert run_job(load_job_spec(spec)).status == "updated"
    code = (
        "import sys; from featcache.jobs import load_job_spec, run_job; "
        f"result = run_job(load_job_spec({str(spec)!r})); "
        "print(result.status, 'torch' in sys.modules, 'lerobot' in sys.modules)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.split() == ["up-to-date", "False", "False"]  # what made it take 5 s: docs/benchmarks.md


def test_added_episodes_are_appended_and_old_rows_stay_byte_identical(sample_dir):
    spec = load_job_spec(spec_file(sample_dir))
    run_job(spec)
    store_path = Path(spec.store)
    old = {c: open_store(store_path).targets(c, range(14)).tobytes() for c in CAMERAS}
    untouched_shard = (store_path / "observation.images.top/features/c/1/0/0").read_bytes()
    append_sample_episodes(sample_dir / "dataset", [4, 3], seed=5)
    result = run_job(spec)
    assert result.status == "updated"
    assert result.extract["frames"] == 2 * 7  # only the new frames, on both cameras
    assert result.extract["grew_from_frames"] == 14
    store = open_store(store_path)
    assert store.num_frames == 21 and store.is_complete
    assert {c: store.targets(c, range(14)).tobytes() for c in CAMERAS} == old
    assert (store_path / "observation.images.top/features/c/1/0/0").read_bytes() == untouched_shard
    assert [h.num_episodes for h in store.provenance.dataset.history] == [3]
    assert store.episode_index().tolist()[14:] == [3, 3, 3, 3, 4, 4, 4]


def test_changed_old_episodes_are_refused_unless_rebuild(sample_dir):
    path = spec_file(sample_dir)
    assert invoke("run", str(path)).exit_code == 0
    shutil.rmtree(sample_dir / "dataset")
    write_sample_dataset(sample_dir / "dataset", lengths=[5, 3, 6], cameras=CAMERAS, image_size=(48, 64), seed=3)
    refused = invoke("run", str(path))
    assert refused.exit_code == 2
    assert "its first 3 episodes are no longer those" in refused.output and "--rebuild" in refused.output
    rebuilt = invoke("run", str(path), "--rebuild")
    assert rebuilt.exit_code == 0, rebuilt.output


def test_a_concurrent_run_is_refused_with_the_lock_code(sample_dir):
    path = spec_file(sample_dir)
    store = load_job_spec(path).store
    summary = sample_dir / "summary.json"
    with lock_held_elsewhere(store) as holder:
        result = invoke("run", str(path), "--summary", str(summary))
    assert result.exit_code == 75
    assert f"being written by another process: pid {holder.pid}" in result.output
    assert json.loads(summary.read_text())["status"] == "lock-held"
    assert not Path(store).exists()


def test_a_lock_held_by_another_live_process_is_refused(sample_dir):
    store = str(sample_dir / "store.zarr")
    with lock_held_elsewhere(store) as holder, pytest.raises(LockHeldError, match=f"pid {holder.pid}"):
        StoreLock(store).acquire()
    with StoreLock(store) as lock:  # the kernel released the dead holder's lock
        assert lock.took_over["pid"] == holder.pid


def test_a_stale_lock_file_is_taken_over(sample_dir):
    path = spec_file(sample_dir)
    store = load_job_spec(path).store
    lock_path(store).write_text(json.dumps({"pid": 999999, "host": "gone", "since": "2026-01-01T00:00:00+00:00"}))
    result = run_job(load_job_spec(path))
    assert result.status == "updated" and result.took_over_lock_of["pid"] == 999999
    assert lock_path(store).read_text() == ""  # released


def test_a_reader_during_an_update_sees_the_old_published_state(sample_dir, monkeypatch):
    import featcache.runner.task as run_module

    spec = load_job_spec(spec_file(sample_dir))
    run_job(spec)
    before = open_store(spec.store)
    old_rows = before.targets("observation.images.top", range(14))
    append_sample_episodes(sample_dir / "dataset", [4], seed=6)
    seen = []
    real_run_unit = run_module.run_unit

    def run_unit_and_look(job, unit):
        receipt = real_run_unit(job, unit)
        during = open_store(spec.store)
        seen.append(during.num_frames)
        np.testing.assert_array_equal(during.targets("observation.images.top", range(14)), old_rows)
        with pytest.raises(KeyError, match="beyond the 14 published"):
            during.targets("observation.images.top", [14])
        return receipt

    monkeypatch.setattr(run_module, "run_unit", run_unit_and_look)
    run_job(spec)
    assert seen and set(seen) == {14}
    assert before.num_frames == 14  # a reader opened before keeps its snapshot
    assert open_store(spec.store).num_frames == 18


def test_training_pairs_the_published_part_of_a_dataset_that_grew_since(sample_dir):
    from glad_train.data import open_paired

    spec = load_job_spec(spec_file(sample_dir))
    run_job(spec)
    append_sample_episodes(sample_dir / "dataset", [4], seed=5)
    paired = open_paired(spec.store, root=str(sample_dir / "dataset"))
    assert len(paired.info.episodes) == 3 and paired.info.num_frames == 14


def test_shards_written_by_a_killed_run_are_verified_before_publishing(sample_dir):
    """A run killed after its extract and before verification; a shard then damaged on disk: the next run, which
    computes nothing new, verifies every unverified shard, recomputes the damaged one, and publishes only then."""
    from dataclasses import replace

    from featcache.runner import extract

    spec = load_job_spec(spec_file(sample_dir))
    extract(spec.source.resolve(), resolve_teacher(spec.teacher), replace(spec.extract, publish=False))  # then killed
    store = open_store(spec.store)
    assert store.published is None and store.book.layout_complete()
    shard_file = Path(spec.store) / store.layout.shard_key("observation.images.wrist", 1)
    data = bytearray(shard_file.read_bytes())
    data[100] ^= 0x01
    shard_file.write_bytes(bytes(data))
    result = run_job(spec)
    assert result.status == "updated" and result.recomputed_damaged == {"observation.images.wrist": [1]}
    assert result.extract["shards_done"] == 1 and result.published["num_frames"] == 14
    published = open_store(spec.store)
    assert published.book.unverified("recompute") == {c: [] for c in CAMERAS}
    assert published.targets("observation.images.wrist", range(14)).shape == (14, 16, 128)
    assert run_job(spec).status == "up-to-date"


@pytest.mark.parametrize(("old", "new", "field"), [
    ("grid = [4, 4]", "grid = [2, 2]", "teacher.grid"),
    ("frames_per_shard = 4", "frames_per_shard = 5", "layout.frames_per_shard"),
    ('name = "vggt-tiny"\nrandom_init = true', 'name = "vggt-tiny"\nrandom_init = true\nseed = 3', "teacher.random_init_seed"),
])  # fmt: skip
def test_a_changed_teacher_or_layout_is_refused_naming_the_field_unless_rebuild(sample_dir, old, new, field):
    assert invoke("run", str(spec_file(sample_dir))).exit_code == 0
    changed = spec_file(sample_dir, **{old: new})
    refused = invoke("run", str(changed))
    assert refused.exit_code == 2 and field in refused.output and "--rebuild" in refused.output, refused.output
    assert '"status": "bad-input"' in refused.output
    rebuilt = invoke("run", str(changed), "--rebuild")
    assert rebuilt.exit_code == 0, rebuilt.output
    assert invoke("run", str(changed)).exit_code == 0


def test_a_rebuild_keeps_the_published_store_until_the_new_one_is_verified(sample_dir, monkeypatch):
    import featcache.runner.task as tasks

    spec = load_job_spec(spec_file(sample_dir))
    run_job(spec)
    old_rows = open_store(spec.store).targets("observation.images.top", range(14))
    real, calls = tasks.run_unit, itertools.count()

    def look_then_fail(job, unit):
        np.testing.assert_array_equal(open_store(spec.store).targets("observation.images.top", range(14)), old_rows)
        if next(calls) == 2:  # the third task to start (tasks run in threads: count atomically)
            raise RuntimeError("the node went away")
        return real(job, unit)

    monkeypatch.setattr(tasks, "run_unit", look_then_fail)
    with pytest.raises(Exception, match="the node went away"):
        run_job(spec, rebuild=True)
    monkeypatch.undo()
    np.testing.assert_array_equal(open_store(spec.store).targets("observation.images.top", range(14)), old_rows)
    assert open_store(rebuild_path(spec.store)).completeness().shards_done == 2
    result = run_job(spec, rebuild=True)  # resumes the replacement, verifies it, swaps it in
    assert result.status == "updated" and result.extract["shards_skipped"] == 2
    assert open_store(spec.store).is_complete


def test_a_byte_flipped_in_a_published_verified_shard_is_found_and_repaired_by_the_next_run(sample_dir):
    spec = load_job_spec(spec_file(sample_dir))
    assert run_job(spec).status == "updated"
    store = open_store(spec.store)
    good = store.targets("observation.images.top", range(14))
    shard_file = Path(spec.store) / store.layout.shard_key("observation.images.top", 1)
    data = bytearray(shard_file.read_bytes())
    data[len(data) // 2] ^= 0x01
    shard_file.write_bytes(bytes(data))
    result = run_job(spec)  # not "up-to-date": its verification records no longer hold for those bytes
    assert result.status == "updated" and result.recomputed_damaged == {"observation.images.top": [1]}
    np.testing.assert_array_equal(open_store(spec.store).targets("observation.images.top", range(14)), good)
    assert run_job(spec).status == "up-to-date"


@pytest.mark.parametrize(("body", "message"), [
    ('[store]\npath = 5\n', "store.path must be a string, got 5"),
    ('[store]\npath = "s"\n[verify]\nlevel = "recompute"\nrecompute = "4"\n', "verify.recompute must be a whole number, got '4'"),
    ('[store]\npath = "s"\n[verify]\nlevel = "recompute"\nrecompute = 0\n', "verify.recompute must be a whole number >= 1"),
    ('[store]\npath = "s"\n[verify]\nlevel = "recompute"\nrecompute = 1000000\n',
     "verify.recompute must be a whole number of frames, at most 100000, got 1000000"),
    ('[store]\npath = "s"\n[source]\nroot = 3\n', "source.root must be a string, got 3"),
    ('[store]\npath = "s"\n[teacher]\nseed = "abc"\n', "teacher.seed must be a whole number, got 'abc'"),
    ('[store]\npath = "s"\n[source]\ncameras = "top"\n', "source.cameras must be a list of strings, got 'top'"),
    ('[store]\npath = "s"\n[cluster]\nworkers = true\n', "cluster.workers must be a whole number, got True"),
    ('[store]\npath = "s"\n[cluster]\nbatch_size = 2.5\n', "cluster.batch_size must be a whole number, got 2.5"),
])  # fmt: skip
def test_spec_values_of_the_wrong_type_are_refused_before_anything_runs(tmp_path, body, message):
    spec = tmp_path / "job.toml"
    spec.write_text(body)
    result = invoke("run", str(spec))
    assert result.exit_code == 2 and message in result.output and not (tmp_path / "s").exists()


def test_a_damaged_store_is_refused_naming_the_fix_and_replaced_by_rebuild(sample_dir):
    path = spec_file(sample_dir)
    spec = load_job_spec(path)
    assert run_job(spec).status == "updated"
    metadata = Path(spec.store) / "zarr.json"
    metadata.write_text(metadata.read_text().replace('"frames_per_shard": 4', '"frames_per_shard": 5'))
    refused = invoke("run", str(path))
    assert refused.exit_code == 2 and "is damaged" in refused.output and "--rebuild" in refused.output
    assert run_job(spec, rebuild=True).status == "updated" and open_store(spec.store).is_complete
    assert run_job(spec).status == "up-to-date"


def test_a_rebuild_recomputes_verifies_and_publishes_every_array_of_a_changed_dataset(sample_dir):
    path, store_path = spec_file(sample_dir), sample_dir / "store.zarr"
    assert invoke("run", str(path)).exit_code == 0
    lam_config = sample_dir / "lam.json"
    lam_config.write_text(json.dumps(tiny_lam_config().to_dict()))
    lam = resolve_teacher("univla-lam", config=lam_config, random_init=True, seed=2)
    extract(SourceSpec(root=str(sample_dir / "dataset")), lam, ExtractOptions(out=str(store_path), progress=False))
    rename_task(sample_dir / "dataset", 0, "stack the blocks")
    refused = invoke("run", str(path))
    assert refused.exit_code == 2 and "its first 3 episodes are no longer those" in refused.output
    rebuilt = invoke("run", str(path), "--rebuild")
    assert rebuilt.exit_code == 0, rebuilt.output
    assert json.loads(rebuilt.stdout)["extract"]["rebuilt_arrays"] == ["latent_actions"]
    fingerprint = open_source(SourceSpec(root=str(sample_dir / "dataset"))).info.fingerprint
    for array in ("features", "latent_actions"):
        store = open_store(store_path, array=array)
        assert store.published.fingerprint == fingerprint and not any(store.book.unverified("checksums").values())
    assert json.loads(invoke("run", str(path)).stdout)["status"] == "up-to-date"
