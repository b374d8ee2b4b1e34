"""Shared fixtures: the reference data beside the repository, small teachers."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REFERENCE_DIR = Path(
    os.environ.get("FEATCACHE_REFERENCE_DIR", Path(__file__).resolve().parents[2] / "shared" / "reference")
)


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    if not REFERENCE_DIR.is_dir():
        pytest.fail(f"reference data not found at {REFERENCE_DIR} (set FEATCACHE_REFERENCE_DIR)")
    return REFERENCE_DIR


@pytest.fixture(scope="session")
def sample_dataset(tmp_path_factory) -> Path:
    """Two cameras (one video, one PNG-in-parquet), four episodes of different lengths."""
    from featcache.sample import write_sample_dataset

    return write_sample_dataset(
        tmp_path_factory.mktemp("datasets") / "sample",
        lengths=[5, 3, 7, 4],
        cameras={"observation.images.top": "video", "observation.images.wrist": "image"},
        image_size=(64, 80),
    )


@pytest.fixture(scope="session")
def tiny_teacher():
    """A random-weight teacher of the reference's small shape, pooled to a 4x4 grid to keep stores small."""
    from featcache.teachers.registry import resolve_teacher

    return resolve_teacher("vggt-tiny", random_init=True, seed=1, grid=(4, 4))


@pytest.fixture(autouse=True)
def _scheduling_unchanged(request):
    """Fail a test that leaves this process in another CPU scheduling policy (real-time policies set by a video
    encoder starve the machine: featcache.sample restores them)."""
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    yield
    after = os.sched_getscheduler(0), os.sched_getparam(0)
    if after != before:
        os.sched_setscheduler(0, before[0], before[1])
        pytest.fail(f"{request.node.nodeid} changed this process's CPU scheduling from {before} to {after}")
