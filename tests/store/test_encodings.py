"""A row encoding is one class and one registration (featcache.encodings): a test encoding storing features as
float32 goes through extraction, reading, glad-train's target reader, verification and conversion with no other
change to featcache."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from featcache.arrays import ARRAY_KINDS, FEATURES
from featcache.convert import convert_store
from featcache.encodings import ENCODINGS, RowEncoding, register_encoding
from featcache.errors import BadInputError
from featcache.runner import ExtractOptions, extract
from featcache.sources import SourceSpec
from featcache.store import open_store
from featcache.verify import verify_store

TOP = "observation.images.top"


class Float32(RowEncoding):
    name = "float32_test"
    dtype = "float32"
    fill_value = float("nan")
    invalid = "NaN/Inf"
    stored_as = "floats"

    def stored_row_shape(self, row_shape):
        return tuple(row_shape)

    def invalid_rows(self, stored):
        return ~np.isfinite(stored).reshape(len(stored), -1).all(axis=1)

    def encode(self, rows, state):
        return rows.astype(np.float32)

    def decode(self, stored, state):
        return stored.astype(np.float16)

    def decode_torch(self, stored, state):
        import torch

        return stored.to(torch.float16)


@pytest.fixture
def float32(monkeypatch):
    encoding = register_encoding(Float32())
    kind = ARRAY_KINDS[FEATURES]
    monkeypatch.setitem(ARRAY_KINDS, FEATURES, replace(kind, encodings=(*kind.encodings, encoding.name)))
    yield encoding.name
    del ENCODINGS[encoding.name]


def test_a_new_encoding_round_trips_through_extract_read_verify_and_convert(float32, sample_dataset, tiny_teacher,
                                                                            tmp_path):  # fmt: skip
    stores = {}
    for dtype in ("float16", float32):
        options = ExtractOptions(out=str(tmp_path / f"{dtype}.zarr"), frames_per_shard=4, target_dtype=dtype,
                                 progress=False)  # fmt: skip
        stores[dtype] = extract(SourceSpec(root=str(sample_dataset)), tiny_teacher, options).store
    half, wide = open_store(stores["float16"]), open_store(stores[float32])
    frames = range(half.num_frames)
    assert wide.layout.dtype == float32 and wide.features(TOP).dtype == np.float32
    assert wide.targets(TOP, frames, encoded=True).dtype == np.float32
    served = wide.targets(TOP, frames)
    assert served.dtype == np.float16 and np.array_equal(served, half.targets(TOP, frames))
    assert wide.book.record(TOP, 0).nbytes > 1.9 * half.book.record(TOP, 0).nbytes
    report = verify_store(stores[float32], recompute=3, array=FEATURES)
    assert report.ok and report.recomputed == 3, report.problems

    import torch

    from glad_train.data.targets import TargetReader

    reader = TargetReader(stores[float32], TOP, array=FEATURES)
    batch = reader({"index": torch.tensor([3, 0, 11])})
    assert batch["targets"].dtype == torch.float32
    assert np.array_equal(reader.decode(batch["targets"]).numpy(), half.targets(TOP, [3, 0, 11]))

    converted = convert_store(stores["float16"], tmp_path / "converted.zarr", float32, array=FEATURES)
    assert converted.published and converted.shards_converted == 2 * 5
    assert np.array_equal(open_store(tmp_path / "converted.zarr").targets(TOP, frames), served)
    with pytest.raises(BadInputError, match="convert re-encodes exact rows only"):
        convert_store(stores[float32], tmp_path / "back.zarr", "int8", array=FEATURES)
