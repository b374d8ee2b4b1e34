"""Writing sample episodes as an RLDS folder, as TFDS writes one: ``dataset_info.json``, ``features.json`` and the
train split's TFRecord shards, one ``tf.train.Example`` per episode (steps flattened: ``steps/observation/<camera>``
a bytes list of JPEG frames, ``steps/action``, ``steps/language_instruction``, ``steps/is_first``/``is_last``).
No TensorFlow: the protobuf wire format of ``Example`` is small enough to write directly."""

from __future__ import annotations

import io
import json
import struct
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from featcache.sample.episodes import SampleEpisode
from featcache.sources.rlds.tfrecord import masked_crc

__all__ = ["encode_example", "write_rlds_episodes", "write_tfrecord"]

_LENGTH_DELIMITED = 2


def _varint(value: int) -> bytes:
    value &= (1 << 64) - 1  # int64 values are written as their 64-bit two's complement
    out = bytearray()
    while True:
        low, value = value & 0x7F, value >> 7
        out.append(low | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _field(number: int, payload: bytes) -> bytes:
    return _varint(number << 3 | _LENGTH_DELIMITED) + _varint(len(payload)) + payload


def _feature(value: list[bytes] | np.ndarray) -> bytes:
    """A ``Feature``: a ``BytesList`` (1), ``FloatList`` (2, packed float32) or ``Int64List`` (3, packed varints)."""
    if isinstance(value, list):
        return _field(1, b"".join(_field(1, item) for item in value))
    if value.dtype.kind == "f":
        return _field(2, _field(1, np.asarray(value, "<f4").tobytes()))
    return _field(3, _field(1, b"".join(_varint(int(v)) for v in np.asarray(value).ravel())))


def encode_example(values: dict[str, list[bytes] | np.ndarray]) -> bytes:
    """``tf.train.Example`` bytes of ``values`` (key → bytes list or numeric array), keys in sorted order."""
    entries = b"".join(_field(1, _field(1, key.encode()) + _field(2, _feature(values[key]))) for key in sorted(values))
    return _field(1, entries)


def write_tfrecord(path: Path, records: Iterable[bytes]) -> None:
    """A TFRecord file of ``records``, framed as TensorFlow frames them (length, both masked CRC32Cs)."""
    with open(path, "wb") as f:
        for data in records:
            length = struct.pack("<Q", len(data))
            f.write(length + struct.pack("<I", masked_crc(length)) + data + struct.pack("<I", masked_crc(data)))


def _jpeg(frame: np.ndarray) -> bytes:
    """TensorFlow's ``encode_jpeg`` at its default quality, as Pillow's quality-95 encoder reproduces it."""
    encoded = io.BytesIO()
    Image.fromarray(frame).save(encoded, format="JPEG", quality=95)
    return encoded.getvalue()


def write_rlds_episodes(root: Path, episodes: Iterable[SampleEpisode], cameras: Sequence[str], name: str,
                        episodes_per_shard: int = 2) -> Path:  # fmt: skip
    """Write ``episodes`` to ``root`` as the RLDS dataset ``name``, ``episodes_per_shard`` episodes to a shard;
    camera ``c`` of an episode becomes ``steps/observation/<last dotted part of c>``."""
    root.mkdir(parents=True, exist_ok=True)
    shards: list[list[bytes]] = []
    for episode in episodes:
        length = episode.length
        values: dict = {f"steps/observation/{camera.rsplit('.', 1)[-1]}": [_jpeg(f) for f in episode.frames[camera]]
                        for camera in cameras}  # fmt: skip
        values["steps/action"] = episode.actions.ravel()
        values["steps/observation/state"] = episode.states.ravel()
        values["steps/language_instruction"] = [episode.task.encode()] * length
        values["steps/is_first"] = np.array([1] + [0] * (length - 1))
        values["steps/is_last"] = np.array([0] * (length - 1) + [1])
        values["episode_metadata/file_path"] = [f"episode_{episode.index}.npy".encode()]
        if not shards or len(shards[-1]) == episodes_per_shard:
            shards.append([])
        shards[-1].append(encode_example(values))
    for number, records in enumerate(shards):
        write_tfrecord(root / f"{name}-train.tfrecord-{number:05d}-of-{len(shards):05d}", records)
    info = {"name": name, "version": "1.0.0",
            "splits": [{"name": "train", "shardLengths": [str(len(records)) for records in shards]}]}  # fmt: skip
    (root / "dataset_info.json").write_text(json.dumps(info))
    (root / "features.json").write_text(json.dumps({"featuresDict": {"features": {}}}))
    return root
