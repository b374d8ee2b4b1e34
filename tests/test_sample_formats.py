"""`featcache sample-dataset --format`: the sample in every layout featcache reads, each extracted as it is."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from featcache.cli import main
from featcache.sample.rlds import encode_example

FORMATS = {"lerobot-v3.0": "--root", "lerobot-v2.1": "--root", "lerobot-v2.0": "--root", "rlds": "--rlds"}


@pytest.mark.parametrize("layout", FORMATS)
def test_the_sample_in_each_layout_extracts_to_its_frames(layout, tmp_path):
    dataset, store, summary = tmp_path / "dataset", tmp_path / "store.zarr", tmp_path / "summary.json"
    written = CliRunner().invoke(main, ["sample-dataset", str(dataset), "--format", layout, "--episodes", "3",
                                        "--image-size", "48x64"])  # fmt: skip
    assert written.exit_code == 0 and f"({layout})" in written.output, written.output
    assert not [p for p in dataset.rglob("*") if p.is_dir() and not any(p.iterdir())]  # no empty folders left
    result = CliRunner().invoke(main, ["extract", FORMATS[layout], str(dataset), "--teacher", "vggt-tiny",
                                       "--random-init", "--grid", "4x4", "--out", str(store), "--summary",
                                       str(summary)])  # fmt: skip
    assert result.exit_code == 0, result.output
    done = json.loads(summary.read_text())
    assert done["published"] and done["frames_total"] == 2 * (12 + 9 + 15)  # two cameras, DEFAULT_LENGTHS' first 3


def test_a_bad_layout_is_one_line(tmp_path):
    result = CliRunner().invoke(main, ["sample-dataset", str(tmp_path / "d"), "--format", "lerobot-v1.6"])
    assert result.exit_code == 2 and "'lerobot-v1.6' is not one of" in result.output
    assert not (tmp_path / "d").exists()


def test_the_example_encoder_writes_what_protobuf_parses():
    """featcache's own tf.train.Example writer, read back by protobuf's parser (tests.helpers declares the messages
    from example.proto): bytes lists, packed floats and packed int64s, negative ones included."""
    from tests.helpers import example_classes

    values = {"steps/observation/image": [b"\xff\xd8jpeg", b""], "steps/action": np.array([0.5, -1.25], np.float32),
              "steps/is_first": np.array([1, 0, -3, 2**40])}  # fmt: skip
    parsed = example_classes()()
    parsed.ParseFromString(encode_example(values))
    feature = parsed.features.feature
    assert list(feature["steps/observation/image"].bytes_list.value) == values["steps/observation/image"]
    assert list(feature["steps/action"].float_list.value) == [0.5, -1.25]
    assert list(feature["steps/is_first"].int64_list.value) == [1, 0, -3, 2**40]
