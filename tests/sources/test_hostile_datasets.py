"""Datasets made to mislead (issue 33): path templates that leave the dataset folder, TFRecord sizes and varints
that would exhaust memory or overflow, shards of two datasets in one folder, and v2.x metadata values of the wrong
kind. Each is refused in one line naming the file and what is wrong in it, exit 2, and nothing is extracted."""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from featcache.cli import main
from featcache.errors import SourceError
from featcache.sources import SourceSpec, open_source
from featcache.sources.rlds.tfrecord import iter_records, masked_crc, parse_example
from tests.helpers import an_example, write_rlds_dataset, write_v2_dataset

CAMERAS = {"observation.images.top": "video", "observation.images.wrist": "image"}
V2_DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V2_VIDEO = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"


@pytest.fixture(scope="module")
def v21(tmp_path_factory) -> Path:
    return write_v2_dataset(tmp_path_factory.mktemp("v2") / "v21", "v2.1", [3, 2], CAMERAS)


@pytest.fixture(scope="module")
def v30(tmp_path_factory) -> Path:
    from featcache.sample import write_sample_dataset

    return write_sample_dataset(tmp_path_factory.mktemp("v3") / "v30", lengths=[3, 2], cameras=CAMERAS,
                                image_size=(48, 64))  # fmt: skip


def _one_line_exit_2(root: Path, out: Path, message: str) -> None:
    result = CliRunner().invoke(main, ["extract", "--root", str(root), "--teacher", "vggt-tiny", "--random-init",
                                       "--grid", "4x4", "--out", str(out)])  # fmt: skip
    errors = [line for line in result.output.splitlines() if line.startswith("Error:")]
    assert result.exit_code == 2 and len(errors) == 1 and message in errors[0], result.output
    assert "Traceback" not in result.output and not out.exists()


def _edit_info(root: Path, **changes) -> None:
    path = root / "meta" / "info.json"
    path.write_text(json.dumps(json.loads(path.read_text()) | changes))


# Item 2: every path a template yields stays in the dataset's folder.

@pytest.mark.parametrize("key, template", [
    ("data_path", "../victim/" + V2_DATA),
    ("data_path", "{victim}/" + V2_DATA),
    ("video_path", "../victim/" + V2_VIDEO),
    ("video_path", "data/../../victim/" + V2_VIDEO),
], ids=["data ..", "data absolute", "video ..", "video via data/.."])
def test_a_v2_template_leaving_the_folder_is_refused(v21, tmp_path, key, template):
    # Another dataset beside it, whose files the template would reach: they would be extracted as this one's.
    victim = Path(shutil.copytree(v21, tmp_path / "victim"))
    root = Path(shutil.copytree(v21, tmp_path / "hostile"))
    template = template.replace("{victim}", str(victim))
    _edit_info(root, **{key: template})
    _one_line_exit_2(root, tmp_path / "s.zarr", f"its {key} template {template!r} yields")


@pytest.mark.parametrize("key, template", [
    ("data_path", "../victim/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"),
    ("video_path", "/tmp/videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"),
])
def test_a_v3_template_leaving_the_folder_is_refused(v30, tmp_path, key, template):
    shutil.copytree(v30, tmp_path / "victim")
    root = Path(shutil.copytree(v30, tmp_path / "hostile"))
    _edit_info(root, **{key: template})
    with pytest.raises(SourceError, match=rf"its {key} template .* yields .*, outside the dataset folder"):
        open_source(SourceSpec(root=str(root)))
    _one_line_exit_2(root, tmp_path / "s.zarr", f"its {key} template {template!r} yields")


def test_a_template_whose_dots_stay_inside_is_read(v21, tmp_path):
    root = Path(shutil.copytree(v21, tmp_path / "dotted"))
    _edit_info(root, data_path="data/./chunk-000/../" + V2_DATA.removeprefix("data/"))
    assert open_source(SourceSpec(root=str(root))).info.num_frames == 5


# Item 3: TFRecord sizes and varints are checked, two datasets in one folder refused.

def _record(length: int, data: bytes) -> bytes:
    header = struct.pack("<Q", length)
    return header + struct.pack("<I", masked_crc(header)) + data + struct.pack("<I", masked_crc(data))


@pytest.mark.parametrize("length", [2**40, 2**62, 2**64 - 1])
def test_a_record_longer_than_its_file_is_a_damaged_record(tmp_path, length):
    path = tmp_path / "a.tfrecord"
    path.write_bytes(_record(3, b"abc") + _record(length, b"xyz"))  # a valid length checksum, a length past the end
    records = iter_records(path)
    assert next(records)[1] == b"abc"
    with pytest.raises(SourceError, match=rf"^{path}: record 1 \(byte 19\): truncated \(7 of {length} bytes\)$"):
        next(records)


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        out.append((value & 0x7F) | (0x80 if value > 0x7F else 0))
        value >>= 7
        if not value:
            return bytes(out)


def _int64_example(payload: bytes) -> bytes:
    """An Example of one feature ``x``: an Int64List whose packed values are ``payload``."""
    int64_list = b"\x0a" + _varint(len(payload)) + payload
    feature = b"\x1a" + _varint(len(int64_list)) + int64_list
    entry = b"\x0a\x01x" + b"\x12" + _varint(len(feature)) + feature
    features = b"\x0a" + _varint(len(entry)) + entry
    return b"\x0a" + _varint(len(features)) + features


def test_an_int64_up_to_64_bits_is_read_as_protobuf_reads_it():
    assert parse_example(_int64_example(_varint(2**64 - 1)))["x"].tolist() == [-1]
    assert parse_example(an_example({"x": np.array([2**63 - 1, -5])}))["x"].tolist() == [2**63 - 1, -5]


@pytest.mark.parametrize("payload", [_varint(2**64), _varint(2**70), b"\xff" * 11 + b"\x01"],
                         ids=["2**64", "2**70", "eleven bytes"])
def test_a_varint_past_64_bits_is_one_line(payload):
    with pytest.raises(SourceError, match=r"^shard s: record 4: not a tf.train.Example \(a varint is longer than 64 "
                                          r"bits\)$"):  # fmt: skip
        parse_example(_int64_example(payload), "shard s: record 4")


@pytest.mark.parametrize("data", [
    b"\x08\x05",  # Example.features as a varint, not a message
    b"\x0a\x03\x0d\x01\x02",  # a fixed32 cut short
    b"\x0a\x04\x0a\x02\x08\x01",  # a map entry as a varint
], ids=["varint message", "short fixed32", "varint entry"])
def test_every_malformed_example_is_one_line(data):
    with pytest.raises(SourceError, match=r"^shard s: record 0: not a tf.train.Example \("):
        parse_example(data, "shard s: record 0")


def test_a_damaged_record_in_an_rlds_folder_names_shard_and_record(tmp_path):
    folder = write_rlds_dataset(tmp_path / "huge" / "1.0.0", [[3, 2]], cameras=("image",))
    shard = next(folder.glob("*.tfrecord-*"))
    records = [data for _, data in iter_records(shard)]
    shard.write_bytes(_record(len(records[0]), records[0]) + _record(2**40, records[1]))
    _one_line_exit_2(folder, tmp_path / "s.zarr", f"{shard}: record 1 (byte {len(records[0]) + 16}): truncated")


def test_an_rlds_folder_holding_two_datasets_shards_is_refused(tmp_path):
    folder = write_rlds_dataset(tmp_path / "mixed" / "1.0.0", [[3], [2]], cameras=("image",))
    other = write_rlds_dataset(tmp_path / "other" / "1.0.0", [[4], [5]], cameras=("image",), name="other_rlds")
    (folder / "sample_rlds-train.tfrecord-00001-of-00002").unlink()
    shutil.copy(other / "other_rlds-train.tfrecord-00001-of-00002", folder)  # shards 0 and 1 of 2, of two datasets
    _one_line_exit_2(folder, tmp_path / "s.zarr", "holds train shards of 2 datasets (other_rlds, sample_rlds)")


# Item 5: v2.x metadata values of the wrong kind.

def _edit_episodes(episode: int, **changes):
    def edit(root: Path) -> None:
        path = root / "meta" / "episodes.jsonl"
        rows = [json.loads(line) for line in path.read_text().splitlines()]
        rows[episode] = {k: v for k, v in (rows[episode] | changes).items() if v is not ...}
        path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return edit


@pytest.mark.parametrize("damage, message", [
    (lambda root: _edit_info(root, fps=0), "meta/info.json: field 'fps' is 0, not a positive number"),
    (lambda root: _edit_info(root, fps="ten"), "meta/info.json: field 'fps' is 'ten', not a positive number"),
    (lambda root: _edit_info(root, chunks_size="abc"), "meta/info.json: field 'chunks_size' is 'abc', not a "
                                                      "positive whole number"),
    (_edit_episodes(1, length=...), "meta/episodes.jsonl, line 2: field 'length' is missing"),
    (_edit_episodes(1, length=-2), "meta/episodes.jsonl, line 2: field 'length' is -2, not a whole number of "
                                   "frames (0 or more)"),
    (_edit_episodes(0, length=2.5), "meta/episodes.jsonl, line 1: field 'length' is 2.5, not a whole number"),
    (_edit_episodes(0, episode_index="0"), "meta/episodes.jsonl, line 1: field 'episode_index' is '0', not a "
                                           "whole number"),
    (_edit_episodes(0, tasks="pick up the red block"), "meta/episodes.jsonl, line 1: field 'tasks' is "
                                                       "'pick up the red block', not a list of strings"),
], ids=["fps 0", "fps ten", "chunks_size abc", "no length", "negative length", "fractional length",
        "string index", "tasks string"])
def test_a_v2_metadata_value_of_the_wrong_kind_is_one_line_exit_2(v21, tmp_path, damage, message):
    root = Path(shutil.copytree(v21, tmp_path / "bad"))
    damage(root)
    _one_line_exit_2(root, tmp_path / "s.zarr", message)
