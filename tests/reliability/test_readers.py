"""Readers never see a half-written shard, and a checksum mismatch is found when asked to check."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from click.testing import CliRunner

from featcache.cli import main
from featcache.errors import StoreError
from featcache.sample import append_sample_episodes
from featcache.store import open_store
from tests.reliability.conftest import TOP, WRIST, run_extract


def test_readers_during_an_update_only_ever_see_whole_published_rows(dataset, tiny_teacher, tmp_path):
    out = tmp_path / "s.zarr"
    run_extract(dataset, tiny_teacher, out)
    published = {c: open_store(out).targets(c, range(19)) for c in (TOP, WRIST)}
    append_sample_episodes(dataset, [6, 5], seed=4)
    stop, problems, reads = threading.Event(), [], [0]

    def read_continuously():
        while not stop.is_set():
            try:
                store = open_store(out, verify_checksums=True)
                for camera in (TOP, WRIST):
                    rows = store.targets(camera, range(min(store.num_frames, 19)))
                    if store.num_frames == 19 and not np.array_equal(rows, published[camera]):
                        problems.append(f"{camera}: rows changed under a reader")
                reads[0] += 1
            except Exception as err:  # any error at all is a failure of the guarantee
                problems.append(repr(err))

    reader = threading.Thread(target=read_continuously)
    reader.start()
    try:
        summary = run_extract(dataset, tiny_teacher, out)  # the last shard grows: rewritten under the reader
    finally:
        stop.set()
        reader.join()
    assert summary.grew_from_frames == 19 and summary.published
    assert problems == [] and reads[0] > 0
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
