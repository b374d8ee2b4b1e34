"""Helpers for the reliability tests: dataset copies to damage, stores stopped part-way, snapshots."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from featcache.runner import ExtractOptions, extract
from featcache.sources import SourceSpec
from featcache.store import open_store
from tests.helpers import stop_after

INJECT_DIR = Path(__file__).parent / "inject"
FRAMES_PER_SHARD = 4
TOP, WRIST = "observation.images.top", "observation.images.wrist"


@pytest.fixture
def dataset(sample_dataset, tmp_path) -> Path:
    """A copy of the session's sample dataset that a test may damage."""
    return Path(shutil.copytree(sample_dataset, tmp_path / "sample"))


def run_extract(dataset: Path, teacher, out: Path, **options):
    return extract(
        SourceSpec(root=str(dataset)), teacher, ExtractOptions(out=str(out), frames_per_shard=FRAMES_PER_SHARD, **options)
    )


def partial_store(monkeypatch, dataset: Path, teacher, out: Path, shards: int = 3) -> Path:
    """A store with its first ``shards`` shards written, then interrupted."""
    stop_after(monkeypatch, shards)
    with pytest.raises(KeyboardInterrupt):
        run_extract(dataset, teacher, out)
    monkeypatch.undo()
    return out


def written_state(store_path: Path) -> dict[str, bytes]:
    """Bytes of every recorded shard and of its record."""
    store = open_store(store_path)
    state = {}
    for camera in store.cameras:
        for shard in store.book.records(camera):
            state[f"{camera}/{shard}"] = (store_path / store.layout.shard_key(camera, shard)).read_bytes()
            state[f"{camera}/{shard}.json"] = (store_path / store.layout.record_path(camera, shard)).read_bytes()
    return state


def assert_records_match_bytes(store_path: Path) -> None:
    """No shard is recorded complete unless its bytes are the ones recorded."""
    store = open_store(store_path)
    for camera in store.cameras:
        for shard in store.book.records(camera):
            store.verify_shard(camera, shard)


def leftovers(store_path: Path) -> list[Path]:
    inside = [*store_path.rglob("*.partial"), *store_path.rglob("*.tmp")] if store_path.exists() else []
    return inside + list(store_path.parent.glob(f".{store_path.name}.*.creating")) + list(
        store_path.rglob("*.next.json") if store_path.exists() else []
    )
