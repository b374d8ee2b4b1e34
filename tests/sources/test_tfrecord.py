"""TFRecord framing and tf.train.Example parsing without TensorFlow: every value of every list kept, both checksums
checked, a damaged record refused by name; cross-checked against protobuf's own encoder of example.proto."""

from __future__ import annotations

import google_crc32c
import numpy as np
import pytest

from featcache.errors import SourceError
from featcache.sources.rlds.tfrecord import iter_records, masked_crc, parse_example, read_record
from tests.helpers import an_example, write_tfrecord


def test_the_checksum_is_crc32c_masked_as_tensorflow_masks_it():
    assert google_crc32c.value(b"123456789") == 0xE3069283  # CRC-32C's check value
    crc = 0xE3069283
    assert masked_crc(b"123456789") == ((crc >> 15 | crc << 17) + 0xA282EAD8) & 0xFFFFFFFF


def test_every_value_of_every_list_is_parsed_as_protobuf_wrote_it(tmp_path):
    images = [bytes([i]) * (100 + i) for i in range(5)]  # a bytes list of 5 values: every one kept
    values = {"steps/observation/image": images, "steps/action": np.arange(35, dtype=np.float32) / 7,
              "steps/is_first": np.array([1, 0, 0, 0, 0]), "episode_metadata/episode_id": np.array([-3, 2**40]),
              "steps/language_instruction": [b"put the cube in the bowl"] * 5}
    write_tfrecord(tmp_path / "a.tfrecord", [an_example(values), an_example({"x": [b""]})])
    records = list(iter_records(tmp_path / "a.tfrecord"))
    assert len(records) == 2
    parsed = parse_example(records[0][1])
    assert parsed["steps/observation/image"] == images
    assert np.array_equal(parsed["steps/action"], values["steps/action"]) and parsed["steps/action"].dtype == np.float32
    assert parsed["steps/is_first"].tolist() == [1, 0, 0, 0, 0]
    assert parsed["episode_metadata/episode_id"].tolist() == [-3, 2**40]
    assert parse_example(records[1][1]) == {"x": [b""]}
    assert read_record(tmp_path / "a.tfrecord", records[1][0]) == records[1][1]


@pytest.mark.parametrize("where, message", [(8, "the length's checksum does not match"),
                                            (20, "the data's checksum does not match"),
                                            (None, "truncated")])  # fmt: skip
def test_a_damaged_record_is_refused_naming_the_file_and_record(tmp_path, where, message):
    path = tmp_path / "a.tfrecord"
    write_tfrecord(path, [an_example({"x": [b"first"]}), an_example({"x": [b"second record"]})])
    data = bytearray(path.read_bytes())
    first = 8 + 4 + len(an_example({"x": [b"first"]})) + 4
    if where is None:
        del data[-6:]
    else:
        data[first + where] ^= 0x01
    path.write_bytes(bytes(data))
    records = iter_records(path)
    assert parse_example(next(records)[1]) == {"x": [b"first"]}  # what comes before is read
    with pytest.raises(SourceError, match=f"a.tfrecord: record 1 \\(byte {first}\\): {message}"):
        next(records)


def test_bytes_that_are_no_example_are_one_line():
    with pytest.raises(SourceError, match="episode 3: not a tf.train.Example"):
        parse_example(b"\x0a\xff\xff\xff\xff\x0f", "episode 3")
