"""TFRecord framing and tf.train.Example parsing without TensorFlow: every value of every list kept, both checksums
checked, a damaged record refused by name; cross-checked against protobuf's own encoder of example.proto."""

from __future__ import annotations

import struct
from pathlib import Path

import google_crc32c
import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from featcache.errors import SourceError
from featcache.sources.tfrecord import iter_records, masked_crc, parse_example, read_record


def example_classes():
    """tf.train.Example's messages, declared here from example.proto and feature.proto (no TensorFlow)."""
    F = descriptor_pb2.FieldDescriptorProto
    proto = descriptor_pb2.FileDescriptorProto(name="example_test.proto", package="tensorflow", syntax="proto3")

    def message(name: str, *fields: tuple[str, int, int, int, str]) -> descriptor_pb2.DescriptorProto:
        msg = proto.message_type.add(name=name)
        for field_name, number, kind, label, type_name in fields:
            msg.field.add(name=field_name, number=number, type=kind, label=label, type_name=type_name or None)
        return msg

    repeated, optional = F.LABEL_REPEATED, F.LABEL_OPTIONAL
    message("BytesList", ("value", 1, F.TYPE_BYTES, repeated, ""))
    message("FloatList", ("value", 1, F.TYPE_FLOAT, repeated, ""))
    message("Int64List", ("value", 1, F.TYPE_INT64, repeated, ""))
    feature = message("Feature", ("bytes_list", 1, F.TYPE_MESSAGE, optional, ".tensorflow.BytesList"),
                      ("float_list", 2, F.TYPE_MESSAGE, optional, ".tensorflow.FloatList"),
                      ("int64_list", 3, F.TYPE_MESSAGE, optional, ".tensorflow.Int64List"))
    feature.oneof_decl.add(name="kind")
    for field in feature.field:
        field.oneof_index = 0
    features = message("Features", ("feature", 1, F.TYPE_MESSAGE, repeated, ".tensorflow.Features.FeatureEntry"))
    entry = features.nested_type.add(name="FeatureEntry")
    entry.field.add(name="key", number=1, type=F.TYPE_STRING, label=optional)
    entry.field.add(name="value", number=2, type=F.TYPE_MESSAGE, label=optional, type_name=".tensorflow.Feature")
    entry.options.map_entry = True
    message("Example", ("features", 1, F.TYPE_MESSAGE, optional, ".tensorflow.Features"))
    pool = descriptor_pool.DescriptorPool()
    pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("tensorflow.Example"))


def an_example(values: dict) -> bytes:
    example = example_classes()()
    for key, value in values.items():
        feature = example.features.feature[key]
        if isinstance(value, list):
            feature.bytes_list.value.extend(value)
        elif value.dtype.kind == "f":
            feature.float_list.value.extend(value.tolist())
        else:
            feature.int64_list.value.extend(value.tolist())
    return example.SerializeToString()


def write_tfrecord(path: Path, records: list[bytes]) -> None:
    with open(path, "wb") as f:
        for data in records:
            length = struct.pack("<Q", len(data))
            f.write(length + struct.pack("<I", masked_crc(length)) + data + struct.pack("<I", masked_crc(data)))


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
