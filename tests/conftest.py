"""Shared fixtures: the reference data carried under tests/reference, small teachers."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Byte-identical copies of the files of ../shared/reference that the tests read, so a clone tests itself
# (tests/test_reference_copies.py keeps them equal where shared/ is beside the clone).
REFERENCE_DIR = Path(__file__).resolve().parent / "reference"


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    return REFERENCE_DIR


@pytest.fixture(scope="session", autouse=True)
def _checkpoint_digests_kept_apart(tmp_path_factory):
    """The suite's memo of checkpoint digests (featcache.teachers.common.checkpoints) in a folder of its own,
    inherited by the commands the tests start."""
    os.environ["FEATCACHE_CACHE_DIR"] = str(tmp_path_factory.mktemp("featcache-cache"))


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


@pytest.fixture(scope="session")
def lam_config_file(tmp_path_factory) -> Path:
    """The small latent action model's configuration (``tests.helpers.tiny_lam_config``) as a file."""
    import json

    from tests.helpers import tiny_lam_config

    path = tmp_path_factory.mktemp("lam") / "lam.json"
    path.write_text(json.dumps(tiny_lam_config().to_dict()))
    return path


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
