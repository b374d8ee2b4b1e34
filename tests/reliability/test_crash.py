"""A real `featcache extract` killed with SIGKILL again and again, then resumed, makes the same store."""

from __future__ import annotations

import os
import random
import shutil
import signal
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


def wait_for(condition, process: subprocess.Popen, timeout: float = 60.0) -> bool:
    """True once ``condition()`` holds; False if the process ended first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        if process.poll() is not None:
            return False
        time.sleep(0.01)
    raise AssertionError("timed out waiting for the extract process")


@pytest.mark.slow
def test_sigkill_at_many_moments_then_resume_gives_identical_arrays(dataset, tiny_teacher, tmp_path):
    reference = tmp_path / "reference.zarr"
    run_extract(dataset, tiny_teacher, reference)
    total = records(reference)
    out, markers = tmp_path / "killed.zarr", tmp_path / "markers"
    markers.mkdir()
    env = os.environ | {
        "PYTHONPATH": os.pathsep.join([str(INJECT_DIR), os.environ.get("PYTHONPATH", "")]),
        "FEATCACHE_TEST_PAUSE_S": str(PAUSE_S),
        "FEATCACHE_TEST_MARKER_DIR": str(markers),
    }
    rng = random.Random(7)
    kills = {"partial": 0, "unrecorded": 0, "between": 0}
    for attempt in range(12):
        process = subprocess.Popen(extract_command(dataset, out), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        phase = ("partial", "unrecorded", "between")[attempt % 3]
        if phase == "between":  # after some more shards are recorded, at a moment of no particular write
            target = records(out) + rng.randint(1, 2)
            reached = wait_for(lambda target=target: records(out) >= target, process)
            time.sleep(rng.uniform(0, PAUSE_S))
        else:  # inside a shard write: bytes staged in a .partial file, or written but not yet recorded
            reached = wait_for(lambda phase=phase: any(markers.glob(f"{phase}.*")), process)
        if not reached:
            assert process.returncode == 0, process.stderr.read().decode()[-3000:]
            break  # the run finished before this kill point
        process.send_signal(signal.SIGKILL)
        process.wait()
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
