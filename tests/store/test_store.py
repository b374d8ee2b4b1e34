"""The store's contract: whole shards with completion records, and a reader that never serves a wrong, unverified
or unwritten row."""

from __future__ import annotations

import json
import os
import shutil
import warnings

import numpy as np
import pytest
import zarr

import featcache.store.writer as writer_module
from featcache.arrays import FEATURES
from featcache.errors import MissingRowsError, StoreError, StoreMismatchError
from featcache.store import (
    DatasetState,
    Provenance,
    StoreLayout,
    StoreLock,
    TeacherIdentity,
    create_store,
    open_existing_store,
    open_store,
    prepare_store,
    swap_in,
)
from featcache.store.layout import PROVENANCE_ATTR, rebuild_path

LAYOUT = StoreLayout(cameras=("cam.top", "cam.wrist"), num_frames=10, row_shape=(4, 6), frames_per_shard=4,
                     array=FEATURES)  # fmt: skip


def provenance(layout: StoreLayout = LAYOUT, episodes: int = 1, **teacher) -> Provenance:
    identity = {"name": "t", "config": {}, "layer": -1, "grid": (2, 2), "window": 1, "preprocessing": "p"} | teacher
    dataset = DatasetState("r", "/data/r", None, "v3.0", 10.0, episodes, layout.num_frames, f"f{episodes}")
    return Provenance(TeacherIdentity.from_dict(identity), dataset, layout, {}, "now")


def rows(start: int, stop: int) -> np.ndarray:
    """Rows that encode their own frame index."""
    return np.broadcast_to(np.arange(start, stop, dtype=np.float16)[:, None, None], (stop - start, 4, 6)).copy()


@pytest.fixture
def writer(tmp_path):
    return create_store(tmp_path / "s.zarr", provenance(), np.zeros(10, np.int64), np.arange(10))


def write_all(writer, camera: str) -> None:
    for shard in range(LAYOUT.num_shards):
        writer.write_shard(camera, shard, rows(*LAYOUT.shard_range(shard)))


def published(writer):
    write_all(writer, "cam.top")
    write_all(writer, "cam.wrist")
    writer.publish()
    return writer


def flip(path, position: int) -> None:
    data = bytearray(path.read_bytes())
    data[position] ^= 0x01
    path.write_bytes(bytes(data))


def test_layout_shards_cover_every_frame_once():
    assert LAYOUT.num_shards == 3
    assert [LAYOUT.shard_range(s) for s in range(3)] == [(0, 4), (4, 8), (8, 10)]


def test_arrays_are_typed_named_and_filled_with_nan(writer):
    store = open_store(writer.path)
    features = store.features("cam.top")
    assert features.shape == (10, 4, 6) and features.dtype == np.float16
    assert features.metadata.dimension_names == ("frame", "patch", "channel")
    assert features.chunks == (1, 4, 6) and features.shards == (4, 4, 6)
    assert np.isnan(features[0]).all()
    assert store.frame_index().tolist() == list(range(10))


def test_zarr_tools_see_only_cameras_and_arrays(writer):
    published(writer)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # zarr warns "Object at … is not recognized" for foreign folders
        members = dict(zarr.open_group(writer.path, mode="r").members(max_depth=None))
    assert sorted(members) == sorted(
        f"{c}{a}" for c in LAYOUT.cameras for a in ("", "/features", "/episode_index", "/frame_index")
    )
    np.testing.assert_array_equal(members["cam.top/features"][5], rows(5, 6)[0])


def test_nothing_is_served_before_the_store_is_published(writer):
    write_all(writer, "cam.top")
    with pytest.raises(MissingRowsError, match="beyond the 0 published yet"):
        open_store(writer.path).targets("cam.top", [0])
    with pytest.raises(StoreError, match="not complete; it cannot be published"):
        writer.publish()


def test_published_rows_are_served_and_unwritten_rows_raise(writer):
    published(writer)
    (writer.path / LAYOUT.record_path("cam.wrist", 1)).unlink()  # as if that shard were never written
    store = open_store(writer.path)
    got = store.targets("cam.top", [9, 0, 3, 3])
    assert got.shape == (4, 4, 6)
    assert got[:, 0, 0].tolist() == [9, 0, 3, 3]
    with pytest.raises(MissingRowsError, match=r"rows not written: 5 \(shards 1\)"):
        store.targets("cam.wrist", [0, 5])
    with pytest.raises(MissingRowsError, match="beyond the 10 published"):
        store.targets("cam.top", [10])


def test_completeness_counts_recorded_shards(writer):
    writer.write_shard("cam.top", 2, rows(8, 10))
    done = open_store(writer.path).completeness("cam.top")
    assert (done.shards_done, done.shards_total, done.frames_done) == (1, 3, 2)
    assert not open_store(writer.path).is_complete


def test_record_holds_the_checksum_of_the_shard_bytes(writer):
    record = writer.write_shard("cam.top", 1, rows(4, 8))
    on_disk = json.loads((writer.path / LAYOUT.record_path("cam.top", 1)).read_text())
    assert on_disk["checksum"] == record.checksum and record.checksum.startswith("sha256:")
    assert on_disk["nbytes"] == (writer.path / LAYOUT.shard_key("cam.top", 1)).stat().st_size
    assert on_disk["store_id"] == open_store(writer.path).provenance.store_id


def test_a_reader_checks_checksums_by_default(writer):
    published(writer)
    flip(writer.path / LAYOUT.shard_key("cam.top", 0), 10)
    with pytest.raises(StoreError, match="shard 0 of cam.top .* fails its checksum"):
        open_store(writer.path).targets("cam.top", [1])
    assert open_store(writer.path, verify_checksums=False).targets("cam.top", [1]).shape == (1, 4, 6)
    assert open_store(writer.path).targets("cam.top", [5])[0, 0, 0] == 5  # other shards are served


def test_one_flipped_bit_in_a_shard_index_is_refused_even_without_checksums(writer):
    published(writer)
    shard_file = writer.path / LAYOUT.shard_key("cam.top", 1)
    size = shard_file.stat().st_size
    flip(shard_file, size - 4 - 16 * 3)  # inside the (offset, nbytes) entry of row 1 of the shard
    with pytest.raises(StoreError, match="chunk index fails its CRC32C"):
        open_store(writer.path, verify_checksums=False).targets("cam.top", [4])


def test_wrong_shape_is_refused(writer):
    with pytest.raises(StoreError, match="features shape"):
        writer.write_shard("cam.top", 0, rows(0, 3))


def test_identity_differences_name_the_field():
    assert provenance().identity_differences(provenance(layer=0)) == ["teacher.layer: store has -1, asked for 0"]
    renamed = provenance()
    renamed = Provenance(renamed.teacher, DatasetState("other", "/moved", None, "v3.0", 10.0, 1, 10, "f1"),
                         LAYOUT, {}, "later")  # fmt: skip
    assert provenance().identity_differences(renamed) == []  # the folder's name is not the content


def test_writers_must_hold_the_lock(writer, tmp_path):
    with pytest.raises(StoreError, match="writers must hold its lock"):
        prepare_store(writer.path, provenance(), (np.zeros(10, np.int64), np.arange(10)), lambda n: f"f{n}")


def test_a_folder_that_is_not_a_store_is_never_replaced(tmp_path):
    folder = tmp_path / "precious"
    folder.mkdir()
    (folder / "data.txt").write_text("keep me")
    with StoreLock(folder), pytest.raises(StoreMismatchError, match="is not a featcache store"):
        prepare_store(folder, provenance(), (np.zeros(10, np.int64), np.arange(10)), lambda n: f"f{n}", rebuild=True)
    assert (folder / "data.txt").read_text() == "keep me"


def test_growing_keeps_rows_quarantine_and_published_state(writer):
    from featcache.store import QuarantineEntry

    published(writer)
    writer.add_quarantine([QuarantineEntry("cam.top", 0, "bad video")])
    before = (writer.path / LAYOUT.shard_key("cam.top", 1)).read_bytes()
    grown = provenance(StoreLayout(**(LAYOUT.to_dict() | {"cameras": LAYOUT.cameras, "num_frames": 13})), episodes=2)
    writer.grow(grown, np.zeros(13, np.int64), np.arange(13))
    store = open_store(writer.path, verify_checksums=False)
    assert store.num_frames == 10 and store.layout.num_frames == 13  # readers still see the published 10
    assert store.frame_index().tolist()[10:] == [10, 11, 12]
    assert sorted(store.book.complete_records("cam.top")) == [0, 1]  # shard 2 now spans [8, 12)
    assert store.quarantine == (QuarantineEntry("cam.top", 0, "bad video"),)
    assert [h.num_episodes for h in store.provenance.dataset.history] == [1]
    assert store.targets("cam.wrist", [9])[0, 0, 0] == 9
    assert (writer.path / LAYOUT.shard_key("cam.top", 1)).read_bytes() == before


def test_a_replaced_shard_stays_readable_through_every_step(writer, monkeypatch):
    """A grown shard's new file replaces the old under a pending record; a crash between the rename and the record
    leaves a file a checking reader accepts, and ``recover`` finishes the replacement."""
    published(writer)
    old_reader = open_store(writer.path)
    assert old_reader.targets("cam.top", [8])[0, 0, 0] == 8  # its file is open from here on
    real = writer_module.write_json_atomic

    def crash_on_the_record(path, data):
        if path.name == "00000002.json":
            raise KeyboardInterrupt  # the process dies here
        return real(path, data)

    monkeypatch.setattr(writer_module, "write_json_atomic", crash_on_the_record)
    with pytest.raises(KeyboardInterrupt):
        # Other bytes than the recorded file's, so that which record accepts which file is seen in the rows read.
        writer.write_shard("cam.top", 2, rows(8, 10) + 100)
    monkeypatch.undo()
    assert (writer.path / LAYOUT.pending_record_path("cam.top", 2)).exists()
    assert open_store(writer.path).targets("cam.top", [9])[0, 0, 0] == 109  # the new file: the pending record's
    assert old_reader.targets("cam.top", [9])[0, 0, 0] == 9  # the file it verified, still open
    writer.recover()
    assert not (writer.path / LAYOUT.pending_record_path("cam.top", 2)).exists()
    open_store(writer.path).verify_shard("cam.top", 2)


def test_a_store_replaced_under_a_reader_is_refused_not_mixed(writer, tmp_path):
    published(writer)
    reader = open_store(writer.path)
    reader.targets("cam.top", [0])
    other = published(create_store(tmp_path / "other.zarr", provenance(), np.zeros(10, np.int64), np.arange(10)))
    with StoreLock(writer.path):
        swap_in(other.path, writer.path)
    assert reader.targets("cam.top", [1])[0, 0, 0] == 1  # a shard it had open: the old store's bytes
    with pytest.raises(StoreError, match="was replaced since it was opened; open it again"):
        reader.targets("cam.top", [5])
    assert open_store(writer.path).provenance.store_id == other.provenance.store_id


def _single_array_attribute(root: zarr.Group, version: int) -> dict:
    """The root attribute as versions 1 and 2 wrote it: the features' provenance itself, its layout's row sizes
    named."""
    features = dict(root.attrs[PROVENANCE_ATTR]["arrays"]["features"]) | {"format_version": version}
    del features["digest"]  # versions 1 and 2 wrote none
    layout = dict(features["layout"])
    del layout["array"]
    layout["num_patches"], layout["feature_dim"] = layout.pop("row_shape")
    return features | {"layout": layout}


def test_format_version_2_stores_are_read_and_become_version_3_when_written(writer):
    published(writer)
    root = zarr.open_group(writer.path, mode="r+")
    root.attrs[PROVENANCE_ATTR] = _single_array_attribute(root, 2)
    store = open_store(writer.path)
    assert store.provenance.format_version == 2 and store.targets("cam.wrist", [7])[0, 0, 0] == 7
    writer_module.StoreWriter(writer.path, "features").publish()
    attribute = zarr.open_group(writer.path, mode="r").attrs[PROVENANCE_ATTR]
    assert attribute["format_version"] == 3 and list(attribute["arrays"]) == ["features"]
    assert open_store(writer.path).targets("cam.wrist", [7])[0, 0, 0] == 7


def test_format_version_1_stores_are_read_but_not_written(writer):
    published(writer)
    root = zarr.open_group(writer.path, mode="r+")
    v1 = _single_array_attribute(root, 1)
    del v1["store_id"]
    for camera in LAYOUT.cameras:
        for record in (writer.path / LAYOUT.records_dir(camera)).glob("*.json"):
            data = json.loads(record.read_text())
            del data["store_id"], data["replaces"]
            target = writer.path / LAYOUT.record_path(camera, data["shard"], version=1)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(json.dumps(data))
        shutil.rmtree(writer.path / LAYOUT.records_dir(camera))
    root.attrs[PROVENANCE_ATTR] = v1
    store = open_store(writer.path)
    assert store.provenance.format_version == 1 and store.targets("cam.wrist", [7])[0, 0, 0] == 7
    with pytest.raises(StoreError, match="format version 1: readable, but this featcache writes only"):
        writer_module.StoreWriter(writer.path, "features")


def test_open_store_refuses_other_folders(tmp_path):
    with pytest.raises(StoreError, match="not a Zarr v3 store"):
        open_store(tmp_path)
    assert open_existing_store(tmp_path / "nothing", array="features") is None


@pytest.mark.parametrize("compressor", ["none", "zstd", "blosc"])
def test_direct_and_zarr_reads_agree_for_every_codec(tmp_path, compressor):
    layout = StoreLayout(cameras=("cam.top",), num_frames=10, row_shape=(4, 6), frames_per_shard=4,
                         compressor=compressor, array=FEATURES)  # fmt: skip
    writer = create_store(tmp_path / "s.zarr", provenance(layout), np.zeros(10, np.int64), np.arange(10))
    values = np.random.default_rng(0).standard_normal((10, 4, 6)).astype(np.float16)
    for shard in range(layout.num_shards):
        writer.write_shard("cam.top", shard, values[slice(*layout.shard_range(shard))])
    writer.publish()
    store = open_store(writer.path)
    picked = [9, 0, 5, 5, 3]
    buffer = np.empty((5, 4, 6), np.float16)
    assert store.targets("cam.top", picked, out=buffer) is buffer
    np.testing.assert_array_equal(buffer, values[picked])
    zarr_read = store.features("cam.top").get_orthogonal_selection((picked, slice(None), slice(None)))
    np.testing.assert_array_equal(zarr_read, values[picked])
    assert store._direct_layout("cam.top") == (compressor == "none")
    with pytest.raises(StoreError, match="out must be a C-contiguous float16 array of shape"):
        store.targets("cam.top", picked, out=np.empty((5, 4, 6), np.float32))


def test_rebuild_path_shares_the_store_lock(tmp_path):
    from featcache.store import lock_path

    assert lock_path(rebuild_path(tmp_path / "s.zarr")) == lock_path(tmp_path / "s.zarr") == tmp_path / "s.zarr.lock"


def test_a_checking_reader_hashes_each_shard_once_however_many_it_keeps_open(writer, monkeypatch):
    import featcache.store.reader as reader_module

    published(writer)
    monkeypatch.setattr(reader_module, "_OPEN_SHARDS", 1)  # every other shard's file is closed between reads
    hashed = []
    real = reader_module.checksum_fd
    monkeypatch.setattr(reader_module, "checksum_fd", lambda fd: hashed.append(fd) or real(fd))
    store = open_store(writer.path)
    for _ in range(3):  # three epochs over every shard of both cameras
        for camera in LAYOUT.cameras:
            assert store.targets(camera, [0, 5, 9])[:, 0, 0].tolist() == [0, 5, 9]
    assert len(hashed) == 2 * LAYOUT.num_shards
    flip(writer.path / LAYOUT.shard_key("cam.top", 1), 40)  # changed in place: another mtime, hashed again
    with pytest.raises(StoreError, match="fails its checksum"):
        store.targets("cam.top", [5])


def _replacement(writer):
    """A complete, published replacement of ``writer``'s store, built where a rebuild is built."""
    replacement = published(create_store(rebuild_path(writer.path), provenance(layer=0), np.zeros(10, np.int64),
                                         np.arange(10)))  # fmt: skip
    return replacement.provenance.store_id


def _crash_at_rename(monkeypatch, number: int) -> None:
    """The ``number``-th ``os.rename`` of the swap dies (a kill), the ones before it done."""
    import featcache.store.swap as swap

    real, calls = os.rename, []

    def rename(source, destination):
        calls.append(source)
        if len(calls) == number:
            raise KeyboardInterrupt
        return real(source, destination)

    monkeypatch.setattr(swap.os, "rename", rename)


@pytest.mark.parametrize("exchange", [True, False], ids=["exchange", "two renames"])
def test_a_swap_cut_short_is_finished_by_the_next_writer(writer, monkeypatch, exchange):
    import featcache.store.swap as swap

    published(writer)
    new_id = _replacement(writer)
    if not exchange:
        monkeypatch.setattr(swap, "_exchange", lambda a, b: False)
    # exchange: killed before the old store leaves the rebuild's name; two renames: between them, no store at all
    _crash_at_rename(monkeypatch, 1 if exchange else 2)
    with StoreLock(writer.path), pytest.raises(KeyboardInterrupt):
        swap_in(rebuild_path(writer.path), writer.path)
    monkeypatch.undo()
    assert writer.path.exists() == exchange
    with StoreLock(writer.path):
        swap.recover_swap(writer.path)
    assert open_store(writer.path).provenance.store_id == new_id and open_store(writer.path).is_complete
    assert sorted(p.name for p in writer.path.parent.iterdir()) == ["s.zarr", "s.zarr.lock"]  # no old copy, no marker


def test_a_swap_cut_short_with_no_whole_replacement_gives_the_old_store_back(writer, monkeypatch):
    import featcache.store.swap as swap

    published(writer)
    old_id = writer.provenance.store_id
    _replacement(writer)
    monkeypatch.setattr(swap, "_exchange", lambda a, b: False)
    _crash_at_rename(monkeypatch, 2)
    with StoreLock(writer.path), pytest.raises(KeyboardInterrupt):
        swap_in(rebuild_path(writer.path), writer.path)
    monkeypatch.undo()
    (rebuild_path(writer.path) / LAYOUT.record_path("cam.top", 0)).unlink()  # the replacement is not whole
    with StoreLock(writer.path):
        swap.recover_swap(writer.path)
    back = open_store(writer.path)
    assert back.provenance.store_id == old_id and back.targets("cam.top", [3])[0, 0, 0] == 3


def test_a_flipped_field_in_the_root_metadata_is_refused(writer):
    published(writer)
    metadata = writer.path / "zarr.json"
    text = metadata.read_text()
    assert '"frames_per_shard": 4' in text
    metadata.write_text(text.replace('"frames_per_shard": 4', '"frames_per_shard": 5'))  # rows would shift
    with pytest.raises(StoreError, match="its provenance is damaged .*differs from its digest"):
        open_store(writer.path)


def test_an_array_metadata_or_index_not_as_published_is_refused_naming_the_file(writer, tmp_path):
    published(writer)
    pristine = tmp_path / "pristine.zarr"
    shutil.copytree(writer.path, pristine)
    array_metadata = writer.path / "cam.wrist" / "features" / "zarr.json"
    array_metadata.write_text(array_metadata.read_text().replace('"little"', '"big"'))  # byte-swapped rows
    with pytest.raises(StoreError, match="cam.wrist/features/zarr.json is not what was published"):
        open_store(writer.path)
    shutil.rmtree(writer.path)
    shutil.copytree(pristine, writer.path)
    index = zarr.open_array(writer.path / "cam.wrist" / "episode_index", mode="r+")
    index[3:6] = 7  # rows of another (quarantined, say) episode
    with pytest.raises(StoreError, match="cam.wrist/episode_index is not what was published"):
        open_store(writer.path)
    assert open_store(pristine).targets("cam.wrist", [3])[0, 0, 0] == 3


def test_a_damaged_index_chunk_is_one_line_naming_the_array(writer):
    published(writer)
    for chunk in (writer.path / "cam.top" / "frame_index").rglob("c/*"):
        chunk.write_bytes(b"\x00garbage" * 4)
    with pytest.raises(StoreError, match="cam.top/frame_index cannot be read"):
        open_store(writer.path)


def test_a_damaged_record_is_said_and_its_shard_is_not_served(writer, caplog):
    import logging

    published(writer)
    (writer.path / LAYOUT.record_path("cam.top", 1)).write_text('{"camera": "cam.top", "shard": ')
    with caplog.at_level(logging.WARNING, logger="featcache"):
        with pytest.raises(MissingRowsError, match="shard 1 of cam.top has no completion record"):
            open_store(writer.path).targets("cam.top", [5])
    assert any("is damaged: its shard counts as not written" in r.getMessage() for r in caplog.records)


def test_a_rebuild_that_cannot_be_read_is_never_deleted(writer, monkeypatch):
    import featcache.store.lifecycle as lifecycle

    published(writer)
    _replacement(writer)
    def unreadable(path, array):
        raise StoreError(f"cannot open store {path}: Input/output error")

    monkeypatch.setattr(lifecycle, "open_existing_store", unreadable)
    with StoreLock(writer.path), pytest.raises(StoreError, match="Input/output error"):
        lifecycle._resumable_rebuild(rebuild_path(writer.path), provenance(layer=0), lambda n: "f1", lambda path: None)
    assert (rebuild_path(writer.path) / "zarr.json").is_file()


def test_a_published_frame_count_beyond_the_array_is_refused(writer):
    from featcache.store.provenance import provenance_digest

    published(writer)
    root = zarr.open_group(writer.path, mode="r+")
    attribute = root.attrs[PROVENANCE_ATTR]
    entry = attribute["arrays"]["features"]
    entry["published"]["num_frames"] = 99
    entry["digest"] = provenance_digest(entry)
    root.attrs[PROVENANCE_ATTR] = attribute
    with pytest.raises(StoreError, match=r"its provenance is damaged \(published 99 frames of 10\)"):
        open_store(writer.path)


def test_a_damaged_compressed_shard_read_without_checksums_is_one_line(tmp_path):
    layout = StoreLayout(cameras=("cam.top", "cam.wrist"), num_frames=10, row_shape=(4, 6), frames_per_shard=4,
                         compressor="zstd", array=FEATURES)  # fmt: skip
    writer = published(create_store(tmp_path / "z.zarr", provenance(layout), np.zeros(10, np.int64), np.arange(10)))
    shard = writer.path / layout.shard_key("cam.top", 1)
    data = bytearray(shard.read_bytes())
    data[8:20] = b"\xff" * 12  # the compressed frame's bytes, not its index
    shard.write_bytes(bytes(data))
    with pytest.raises(StoreError, match=r"shard 1 of cam.top cannot be decoded \(.*\); check it with featcache verify"):
        open_store(writer.path, verify_checksums=False).targets("cam.top", [5])
