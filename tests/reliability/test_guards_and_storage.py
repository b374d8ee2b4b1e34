"""The teacher output guard, full disks and read-only stores: clear errors, nothing recorded that is not done."""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from featcache.errors import StoreError
from featcache.runner import ExtractFailed
from featcache.store import StoreWriter, open_store
from tests.helpers import lock_held_elsewhere
from tests.reliability.conftest import assert_records_match_bytes, partial_store, run_extract, written_state


class OverflowingTeacher:
    """Stands in for a teacher whose features exceed float16's range on some frames."""

    feature_dim = 128

    def prepare(self, windows):
        return windows

    def encode(self, windows):
        values = torch.ones(len(windows), 16, 128)
        values[-1] = 1e6  # beyond float16's 65504: would be stored as inf
        return values


def test_non_finite_teacher_output_is_never_stored(monkeypatch, dataset, tiny_teacher, tmp_path):
    import featcache.runner.task as task

    monkeypatch.setattr(task, "load_teacher", lambda spec, device: OverflowingTeacher())
    with pytest.raises(ExtractFailed, match=r"not finite \(NaN/Inf, or beyond float16's range\) at frames \[3\]"):
        run_extract(dataset, tiny_teacher, tmp_path / "s.zarr")
    store = open_store(tmp_path / "s.zarr")
    assert store.book.records("observation.images.top") == {} and store.published is None


def test_injected_enospc_is_a_clear_error_and_records_nothing(monkeypatch, dataset, tiny_teacher, tmp_path):
    import featcache.store.writer as writer

    out = partial_store(monkeypatch, dataset, tiny_teacher, tmp_path / "s.zarr", shards=2)
    before = written_state(out)

    def disk_full(path, mode="r", *args, **kwargs):
        if "w" in mode:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return open(path, mode, *args, **kwargs)

    monkeypatch.setattr(writer, "open", disk_full, raising=False)  # the shard writer's files only
    with pytest.raises(ExtractFailed, match="cannot write shard 2 of observation.images.top in .*: No space left on device"):
        run_extract(dataset, tiny_teacher, out)
    monkeypatch.undo()
    assert written_state(out) == before
    assert_records_match_bytes(out)


def _mount_tmpfs(where: Path, size: str) -> bool:
    where.mkdir()
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True).returncode == 0


@pytest.fixture
def small_filesystem(tmp_path):
    """A 1 MiB tmpfs (needs root, as on the developers' and CI machines)."""
    where = tmp_path / "small"
    if not _mount_tmpfs(where, "1m"):
        pytest.skip("cannot mount a tmpfs here; test_injected_enospc covers the same path")
    yield where
    subprocess.run(["umount", "-l", str(where)], check=False)


def test_a_really_full_disk(dataset, tiny_teacher, small_filesystem):
    # 64 KiB per frame (16x16 patches of 128 float16 channels), 38 frames: more than the 1 MiB there is.
    from featcache.teachers.registry import resolve_teacher

    teacher = resolve_teacher("vggt-tiny", random_init=True, seed=1, grid=(16, 16))
    out = small_filesystem / "s.zarr"
    with pytest.raises((ExtractFailed, StoreError), match="No space left on device"):
        run_extract(dataset, teacher, out)
    if (out / "zarr.json").exists():
        assert_records_match_bytes(out)
        assert open_store(out).published is None


def test_a_read_only_store_is_a_clear_error(dataset, tiny_teacher, tmp_path):
    where = tmp_path / "ro"
    if not _mount_tmpfs(where, "8m"):
        pytest.skip("cannot mount a tmpfs here; test_injected_read_only covers the same path")
    try:
        out = where / "s.zarr"
        run_extract(dataset, tiny_teacher, out)
        shutil.rmtree(out / "observation.images.top" / "features" / "_records")  # as if unfinished
        subprocess.run(["mount", "-o", "remount,ro", str(where)], check=True)
        with pytest.raises(StoreError, match=f"store {out} is not writable: .*Read-only file system"):
            run_extract(dataset, tiny_teacher, out)
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def test_injected_read_only(monkeypatch, dataset, tiny_teacher, tmp_path):
    out = partial_store(monkeypatch, dataset, tiny_teacher, tmp_path / "s.zarr", shards=1)

    def read_only(self, data):
        raise OSError(errno.EROFS, "Read-only file system", str(self))

    monkeypatch.setattr(Path, "write_bytes", read_only)
    with pytest.raises(StoreError, match="is not writable: Read-only file system"):
        StoreWriter(out, "features")


def test_one_store_one_lock_whatever_path_names_it(dataset, tmp_path):
    import threading

    from featcache.errors import LockHeldError
    from featcache.store import StoreLock, open_store
    from featcache.teachers.registry import resolve_teacher
    from tests.reliability.conftest import run_extract

    teacher = resolve_teacher("vggt-tiny", random_init=True, seed=1, grid=(4, 4))
    real, link = tmp_path / "real.zarr", tmp_path / "lnk.zarr"
    run_extract(dataset, teacher, real)
    link.symlink_to(real)
    with lock_held_elsewhere(real) as holder, pytest.raises(LockHeldError, match=f"pid {holder.pid} "):
        run_extract(dataset, teacher, link)  # through the link: the real store's lock
    other = resolve_teacher("vggt-tiny", random_init=True, seed=1, grid=(4, 4), layer=0)
    summary = run_extract(dataset, other, link, overwrite=True)
    assert summary.published and link.is_symlink() and link.resolve() == real  # the store replaced, not the link
    assert open_store(real).provenance.teacher.params["layer"] == 0
    # Within a process, another thread is refused as another process is; the holding thread re-enters.
    refused = []
    with StoreLock(real), StoreLock(link):
        thread = threading.Thread(target=lambda: refused.append(_try_lock(real)))
        thread.start()
        thread.join()
    assert refused == ["refused"]


def _try_lock(store) -> str:
    from featcache.errors import LockHeldError
    from featcache.store import StoreLock

    try:
        with StoreLock(store):
            return "held"
    except LockHeldError:
        return "refused"


@pytest.mark.parametrize("planted", ["symlink", "hardlink", "fifo"])
def test_a_lock_file_planted_beside_a_store_is_refused_and_what_it_names_kept(planted, tmp_path, sample_dataset):
    """extract, run and convert truncate and write their lock: under a symlink, a hard link or a FIFO planted in its
    name they would destroy another file (or hang); each refuses in one line, and the file it names is untouched."""
    from click.testing import CliRunner

    from featcache.cli import main

    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    base = tmp_path / "base.zarr"
    extract = ["extract", "--root", str(sample_dataset), "--teacher", "vggt-tiny", "--random-init", "--grid", "4x4"]
    assert CliRunner().invoke(main, [*extract, "--out", str(base)]).exit_code == 0

    def plant(store: Path) -> Path:
        lock = store.with_name(store.name + ".lock")
        if planted == "symlink":
            lock.symlink_to(victim)
        elif planted == "hardlink":
            os.link(victim, lock)
        else:
            os.mkfifo(lock)
        return lock

    spec = tmp_path / "job.toml"
    spec.write_text(f'[source]\nroot = "{sample_dataset}"\n[teacher]\nname = "vggt-tiny"\nrandom_init = true\n'
                    f'grid = [4, 4]\n[store]\npath = "{tmp_path / "run.zarr"}"\n')  # fmt: skip
    commands = {
        "extract": [*extract, "--out", str(tmp_path / "new.zarr")],
        "run": ["run", str(spec)],
        "convert": ["convert", str(base), "--target-dtype", "int8", "--out", str(tmp_path / "int8.zarr")],
    }
    for name, command in commands.items():
        store = Path(command[command.index("--out") + 1]) if "--out" in command else tmp_path / "run.zarr"
        lock = plant(store)
        result = CliRunner().invoke(main, command)
        assert result.exit_code != 0, name
        assert "not a lock file (remove it)" in result.output and str(lock) in result.output, (name, result.output)
        assert victim.read_text() == "precious\n", name
        assert not store.exists(), name
        lock.unlink()
