"""A real `featcache extract` killed with SIGKILL again and again, then resumed, makes the same store.

Each killed run is a process forked from a warm parent (a forkserver that has imported featcache, torch and the
fault injection once) rather than a cold interpreter, so the kills cost no start-up."""

from __future__ import annotations

import multiprocessing
import os
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from featcache.store import open_store
from tests.reliability.conftest import (
    FRAMES_PER_SHARD,
    INJECT_DIR,
    assert_records_match_bytes,
    leftovers,
    run_extract,
)
from tests.runner.test_extract import shard_bytes

FEATCACHE = str(Path(sys.executable).with_name("featcache"))
PAUSE_S = 0.4


def extract_command(dataset: Path, out: Path) -> list[str]:
    return [
        FEATCACHE, "--log-format", "json", "extract", "--root", str(dataset), "--teacher", "vggt-tiny",
        "--random-init", "--seed", "1", "--grid", "4x4", "--frames-per-shard", str(FRAMES_PER_SHARD), "--out", str(out),
    ]  # fmt: skip


def records(out: Path) -> int:
    return len([p for p in out.glob("*/features/_records/*.json") if ".next." not in p.name]) if out.exists() else 0


def wait_for(condition, process: multiprocessing.Process, timeout: float = 60.0) -> bool:
    """True once ``condition()`` holds; False if the process ended first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        if not process.is_alive():
            return False
        time.sleep(0.01)
    raise AssertionError("timed out waiting for the extract process")


def _paused_extract(args: list[str], markers: str, log: str) -> None:
    """A forked child: ``featcache extract`` as the command line runs it, pausing at every shard write."""
    sys.path.insert(0, str(INJECT_DIR))
    from sitecustomize import pause_at_shard_writes

    from featcache.cli import main

    with open(log, "w") as errors:
        os.dup2(errors.fileno(), 2)
        pause_at_shard_writes(PAUSE_S, markers)
        main(args, prog_name="featcache")  # exits with the command's code


def warm_parent() -> multiprocessing.context.BaseContext:
    """A forkserver that imports the command's modules once; every process started from it is forked, warm."""
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["featcache.cli", "featcache.runner.task", "featcache.teachers.vggt.teacher"])
    return context


@pytest.mark.slow
def test_sigkill_at_many_moments_then_resume_gives_identical_arrays(dataset, tiny_teacher, tmp_path):
    reference = tmp_path / "reference.zarr"
    run_extract(dataset, tiny_teacher, reference)
    total = records(reference)
    out, markers, log = tmp_path / "killed.zarr", tmp_path / "markers", tmp_path / "stderr.txt"
    markers.mkdir()
    context = warm_parent()
    rng = random.Random(7)
    kills = {"partial": 0, "unrecorded": 0, "between": 0}
    for attempt in range(12):
        process = context.Process(target=_paused_extract, args=(extract_command(dataset, out)[1:], str(markers), str(log)))
        process.start()
        phase = ("partial", "unrecorded", "between")[attempt % 3]
        if phase == "between":  # after some more shards are recorded, at a moment of no particular write
            target = records(out) + rng.randint(1, 2)
            reached = wait_for(lambda target=target: records(out) >= target, process)
            time.sleep(rng.uniform(0, PAUSE_S))
        else:  # inside a shard write: bytes staged in a .partial file, or written but not yet recorded
            reached = wait_for(lambda phase=phase: any(markers.glob(f"{phase}.*")), process)
        if not reached:
            process.join()
            assert process.exitcode == 0, log.read_text()[-3000:]
            break  # the run finished before this kill point
        process.kill()  # SIGKILL
        process.join()
        for marker in markers.iterdir():
            marker.unlink()
        kills[phase] += 1
        if out.exists() and (out / "zarr.json").exists():
            assert_records_match_bytes(out)  # nothing half-written is ever recorded complete
    assert sum(kills.values()) >= 10, kills
    assert kills["partial"] >= 3 and kills["unrecorded"] >= 3, kills
    finished = subprocess.run(extract_command(dataset, out), env=os.environ, capture_output=True, text=True, timeout=300)
    assert finished.returncode == 0, finished.stderr[-2000:]
    assert records(out) == total
    assert shard_bytes(out) == shard_bytes(reference)
    assert open_store(out).is_complete
    assert leftovers(out) == []
    shutil.rmtree(markers)
