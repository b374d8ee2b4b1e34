"""A checkpoint's sha256 is computed once per version of the file, and a hub cache's blob name is its digest."""

from __future__ import annotations

import hashlib
import os

import pytest

import featcache.teachers.common.checkpoints as checkpoints
from featcache.teachers.common.checkpoints import pinned_sha256


@pytest.fixture
def hashes(monkeypatch, tmp_path):
    """Counts the files actually hashed; the memo in a folder of this test's own."""
    monkeypatch.setenv("FEATCACHE_CACHE_DIR", str(tmp_path / "cache"))
    seen = []
    real = checkpoints.file_sha256

    def counting(path):
        seen.append(path)
        return real(path)

    monkeypatch.setattr(checkpoints, "file_sha256", counting)
    return seen


def test_a_checkpoint_is_hashed_once_until_it_changes(hashes, tmp_path):
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(b"weights, version 1")
    first = pinned_sha256(weights)
    assert first == hashlib.sha256(b"weights, version 1").hexdigest()
    assert pinned_sha256(weights) == first and len(hashes) == 1
    weights.write_bytes(b"weights, version 2")  # rewritten: another size and mtime
    assert pinned_sha256(weights) == hashlib.sha256(b"weights, version 2").hexdigest() and len(hashes) == 2
    stat = weights.stat()
    os.utime(weights, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1))  # touched: hashed again, to be sure
    pinned_sha256(weights)
    assert len(hashes) == 3


def test_a_replaced_file_of_the_same_size_and_time_is_hashed_again(hashes, tmp_path):
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(b"aaaa")
    pinned_sha256(weights)
    stat = weights.stat()
    replacement = tmp_path / "new"
    replacement.write_bytes(b"bbbb")
    os.utime(replacement, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    os.replace(replacement, weights)  # another inode
    assert pinned_sha256(weights) == hashlib.sha256(b"bbbb").hexdigest() and len(hashes) == 2


def test_a_hub_cache_file_is_pinned_by_its_blob_name_without_reading_it(hashes, tmp_path):
    digest = hashlib.sha256(b"lfs object").hexdigest()
    blob = tmp_path / "models--lab--vggt" / "blobs" / digest
    blob.parent.mkdir(parents=True)
    blob.write_bytes(b"lfs object")
    snapshot = tmp_path / "models--lab--vggt" / "snapshots" / "abc" / "model.safetensors"
    snapshot.parent.mkdir(parents=True)
    snapshot.symlink_to(blob)
    assert pinned_sha256(snapshot) == digest and hashes == []


def test_an_unwritable_or_damaged_memo_only_costs_a_hash(hashes, tmp_path, monkeypatch):
    weights = tmp_path / "model.pt"
    weights.write_bytes(b"w")
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / "checkpoint-sha256.json").write_text("{not json")
    assert pinned_sha256(weights) == hashlib.sha256(b"w").hexdigest()
    monkeypatch.setenv("FEATCACHE_CACHE_DIR", "/proc/no-such-place")
    assert pinned_sha256(weights) == hashlib.sha256(b"w").hexdigest() and len(hashes) == 2
