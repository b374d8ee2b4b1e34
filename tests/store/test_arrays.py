"""Store arrays are kinds declared once (featcache.arrays): a new kind (and a new row encoding of it,
featcache.encodings) works end to end from its declaration, an array of a kind this featcache does not know is kept
as it is, and every kind's invalid rows are refused."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import zarr

from featcache.arrays import ARRAY_KINDS, FEATURES, ArrayKind, array_kind, register_array_kind
from featcache.encodings import ENCODINGS, RowEncoding, register_encoding
from featcache.errors import NonFiniteTargetsError, StoreError
from featcache.store import StoreLayout, StoreLock, StoreWriter, create_store, open_store, swap_in
from featcache.store.layout import PROVENANCE_ATTR
from featcache.verify import verify_store
from tests.store.test_store import LAYOUT, provenance, published, rows

class Millimetres(RowEncoding):
    """Depths served in metres, stored in millimetres (int16)."""

    name = "depth_mm_test"
    dtype = "int16"
    fill_value = -1
    invalid = "negative depths"

    def stored_row_shape(self, row_shape):
        return tuple(row_shape)

    def invalid_rows(self, stored):
        return (stored < 0).any(axis=1)

    def encode(self, rows, state):
        return np.where(np.isfinite(rows), np.rint(rows * 1000), -1).astype(np.int16)

    def decode(self, stored, state):
        return stored.astype(np.float32) / 1000

    def decode_torch(self, stored, state):
        return stored.float() / 1000


MILLIMETRES = Millimetres()
DEPTH = ArrayKind(
    name="depth_test",
    dtype="float32",
    dimension_names=("frame", "pixel"),
    fill_value=float("nan"),
    invalid="NaN/Inf",
    invalid_rows=lambda r: ~np.isfinite(r).all(axis=1),
    difference=lambda a, b: float(np.abs(a - b).max()),
    recompute_tolerance=0,
    encodings=(MILLIMETRES.name,),
)


@pytest.fixture
def depth_kind():
    register_encoding(MILLIMETRES)
    register_array_kind(DEPTH)
    yield DEPTH
    del ARRAY_KINDS[DEPTH.name], ENCODINGS[MILLIMETRES.name]


def depth_provenance(cameras=LAYOUT.cameras, episodes: int = 1):
    layout = StoreLayout(cameras=cameras, num_frames=10, row_shape=(3,), frames_per_shard=4, array=DEPTH.name,
                         compressor="blosc", dtype=MILLIMETRES.name)  # fmt: skip
    return provenance(layout, episodes)


def test_a_new_kind_is_one_declaration_from_writing_to_verifying(depth_kind, tmp_path):
    writer = create_store(tmp_path / "d.zarr", depth_provenance(), np.zeros(10, np.int64), np.arange(10))
    for camera in LAYOUT.cameras:
        for shard in range(3):
            start, stop = writer.layout.shard_range(shard)
            writer.write_shard(camera, shard, np.arange(start, stop, dtype=np.int16)[:, None].repeat(3, 1))
    writer.publish()
    store = open_store(tmp_path / "d.zarr", array=DEPTH.name)
    raw = store.features("cam.top")
    assert raw.dtype == np.int16 and raw.metadata.dimension_names == ("frame", "pixel") and raw.fill_value == -1
    np.testing.assert_allclose(store.targets("cam.wrist", [9, 2]), [[0.009] * 3, [0.002] * 3])  # decoded
    assert store.features("cam.wrist")[9].tolist() == [9, 9, 9]  # the raw array holds what was stored
    blosc = json.loads((tmp_path / "d.zarr/cam.top/depth_test/zarr.json").read_text())["codecs"][0]["configuration"]
    assert blosc["codecs"][1]["configuration"]["typesize"] == 2  # from int16, not a fixed value
    assert verify_store(tmp_path / "d.zarr", array=DEPTH.name).ok


def test_the_compressors_byte_size_follows_the_kinds_dtype():
    assert array_kind(FEATURES).compressors("blosc").typesize == 2
    codes = array_kind("latent_actions").compressors("blosc")
    assert codes.typesize == 1 and str(getattr(codes.shuffle, "value", codes.shuffle)) == "noshuffle"


def test_a_kinds_invalid_rows_are_refused_by_the_writer_naming_the_frames(depth_kind, tmp_path):
    writer = create_store(tmp_path / "d.zarr", depth_provenance(), np.zeros(10, np.int64), np.arange(10))
    bad = np.ones((4, 3), np.int16)
    bad[2, 1] = -5
    with pytest.raises(NonFiniteTargetsError, match=r"depth_test rows of cam.top at frames \[6\] hold negative depths"):
        writer.write_shard("cam.top", 1, bad)
    assert writer.book.record("cam.top", 1) is None and not (tmp_path / "d.zarr/cam.top/depth_test/c/1/0").exists()


def test_features_with_nan_are_refused_unless_their_episode_is_quarantined(writer):
    nan_row = rows(0, 4)
    nan_row[1] = np.nan
    with pytest.raises(NonFiniteTargetsError, match=r"features rows of cam.top at frames \[1\] hold NaN/Inf"):
        writer.write_shard("cam.top", 0, nan_row)
    # Every frame of this store is of episode 0: quarantined, its rows are the fill value on purpose.
    record = writer.write_shard("cam.top", 0, nan_row, [{"episode": 0, "error": "bad frame"}])
    assert record.quarantined == [{"episode": 0, "error": "bad frame"}]


def _add_future_array(path):
    """What a newer featcache writes: an array of a kind unknown here, with its own folder per camera."""
    root = zarr.open_group(path, mode="r+")
    for camera in LAYOUT.cameras:
        root.require_group(camera).create_array("future", shape=(10, 2), dtype="int32", fill_value=0)[:] = 7
    attribute = root.attrs[PROVENANCE_ATTR]
    future = {"format": "glad-featcache", "format_version": 9, "teacher": {"name": "tomorrow"}, "novel": [1, 2]}
    root.attrs[PROVENANCE_ATTR] = attribute | {"arrays": attribute["arrays"] | {"future": future}}
    return future


def test_an_unknown_array_is_kept_opaque_and_read_only(writer):
    published(writer)
    future = _add_future_array(writer.path)
    store = open_store(writer.path)
    assert store.opaque_arrays == ("future",) and store.targets("cam.top", [3])[0, 0, 0] == 3
    with pytest.raises(StoreError, match="its future array is of a kind this featcache does not know"):
        open_store(writer.path, array="future")
    StoreWriter(writer.path, "features").publish()  # rewrites the root attribute
    assert zarr.open_group(writer.path, mode="r").attrs[PROVENANCE_ATTR]["arrays"]["future"] == future


def test_an_unknown_array_is_carried_into_a_rebuild(writer, tmp_path):
    published(writer)
    future = _add_future_array(writer.path)
    built = create_store(tmp_path / "b.zarr", provenance(layer=0), np.zeros(10, np.int64), np.arange(10))
    for camera in LAYOUT.cameras:
        for shard in range(3):
            built.write_shard(camera, shard, rows(*LAYOUT.shard_range(shard)))
    built.publish()
    with StoreLock(writer.path):
        swap_in(built.path, writer.path)
    root = zarr.open_group(writer.path, mode="r")
    assert root.attrs[PROVENANCE_ATTR]["arrays"]["future"] == future
    assert (root["cam.wrist/future"][:] == 7).all()
    assert open_store(writer.path).provenance.teacher.params["layer"] == 0


def test_a_teachers_own_parameters_are_compared_whatever_they_are():
    base = provenance(novel_setting=1)
    assert base.identity_differences(provenance(novel_setting=2)) == ["teacher.novel_setting: store has 1, asked for 2"]
    assert base.identity_differences(provenance()) == [
        "teacher.novel_setting: store has 1, asked for 'not recorded'"
    ]


def test_the_store_refuses_a_layout_whose_rows_do_not_fit_the_kind():
    with pytest.raises(StoreError, match=r"row shape \[4\] of features: expected 2 positive sizes \(patch, channel\)"):
        replace(LAYOUT, row_shape=(4,))
    with pytest.raises(StoreError, match="unknown store array 'depths'"):
        replace(LAYOUT, array="depths")



@pytest.fixture
def writer(tmp_path):
    return create_store(tmp_path / "s.zarr", provenance(), np.zeros(10, np.int64), np.arange(10))
