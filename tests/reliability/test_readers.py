"""Readers never see a half-written shard, and a checksum mismatch is found when asked to check."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from featcache.cli import main
from featcache.errors import StoreError
from featcache.sample import append_sample_episodes
from featcache.store import open_store
from tests.reliability.conftest import TOP, WRIST, run_extract


def test_readers_during_an_update_only_ever_see_whole_published_rows(dataset, tiny_teacher, tmp_path, monkeypatch):
    """A reader opened at every durable step of the update (each file renamed into place, each record written)
    reads the published rows unchanged: the steps are hooked, not raced, so every window between them is read."""
    import featcache.store.writer as writer_module

    out = tmp_path / "s.zarr"
    run_extract(dataset, tiny_teacher, out)
    published = {c: open_store(out).targets(c, range(19)) for c in (TOP, WRIST)}
    held = open_store(out)  # a reader opened before the update, reading on through it
    append_sample_episodes(dataset, [6, 5], seed=4)
    steps = []

    def read_now(step: str) -> None:
        for store in (open_store(out, verify_checksums=True), held):
            for camera in (TOP, WRIST):
                rows = store.targets(camera, range(19))
                assert np.array_equal(rows, published[camera]), f"{camera}: rows changed under a reader at {step}"
        steps.append(step)

    def hooked(real, step, path_argument):
        def call(*args, **kwargs):
            result = real(*args, **kwargs)
            read_now(f"{step} {args[path_argument]}")
            return result
        return call

    monkeypatch.setattr(writer_module, "_replace_into_place", hooked(writer_module._replace_into_place, "renamed", 1))
    monkeypatch.setattr(writer_module, "write_json_atomic", hooked(writer_module.write_json_atomic, "recorded", 0))
    summary = run_extract(dataset, tiny_teacher, out, threads_per_worker=1)  # the last shard grows: replaced
    assert summary.grew_from_frames == 19 and summary.published
    # The grown shard's three steps (pending record, file, record) were each read after.
    assert any(s.startswith("recorded") and s.endswith(".next.json") for s in steps)
    assert sum(s.startswith("renamed") for s in steps) >= 2 and len(steps) >= 6
    assert open_store(out).num_frames == 30


def test_a_checksum_mismatch_is_found_by_verify_and_by_a_checking_reader(dataset, tiny_teacher, tmp_path):
    out = tmp_path / "s.zarr"
    run_extract(dataset, tiny_teacher, out)
    shard = out / open_store(out).layout.shard_key(WRIST, 1)
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x01
    shard.write_bytes(bytes(data))
    result = CliRunner().invoke(main, ["verify", str(out)], catch_exceptions=False)
    assert result.exit_code == 1 and f"shard 1 of {WRIST}" in result.output and "fails its checksum" in result.output
    with pytest.raises(StoreError, match=f"shard 1 of {WRIST} .* fails its checksum"):
        open_store(out, verify_checksums=True).targets(WRIST, [5])
    assert open_store(out, verify_checksums=True).targets(WRIST, [0]).shape == (1, 16, 128)  # other shards are fine
    assert "rerun the featcache extract that made it" in result.output  # the fix is named


def test_a_rerun_of_extract_recomputes_a_damaged_shard(dataset, tiny_teacher, tmp_path):
    out = tmp_path / "s.zarr"
    run_extract(dataset, tiny_teacher, out)
    shard = out / open_store(out).layout.shard_key(WRIST, 1)
    good = shard.read_bytes()
    shard.write_bytes(good[:100] + bytes([good[100] ^ 0x01]) + good[101:])
    summary = run_extract(dataset, tiny_teacher, out)
    assert summary.recomputed_damaged == {WRIST: [1]} and summary.shards_done == 1 and summary.published
    assert shard.read_bytes() == good  # the same teacher computes the same bytes
    assert CliRunner().invoke(main, ["verify", str(out)]).exit_code == 0
    assert run_extract(dataset, tiny_teacher, out).recomputed_damaged == {}  # nothing re-hashed needlessly
