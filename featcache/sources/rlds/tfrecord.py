"""TFRecord files and ``tf.train.Example`` records, read without TensorFlow (RLDS datasets are TFDS TFRecord shards
of one ``Example`` per episode).

A record is framed as ``uint64 length``, ``uint32 masked CRC32C(length)``, ``length`` bytes of data and ``uint32
masked CRC32C(data)``, all little-endian; both checksums are checked, so a damaged record is refused, never skipped.
Records are read one at a time: an episode's bytes are in memory, never a whole shard, and a length is compared with
what the file holds before anything is read (a damaged length with a matching checksum would ask for terabytes). ``Example`` is parsed from
the protobuf wire format (``example.proto``, ``feature.proto``): a map from feature name to a list of bytes,
floats or int64s, every value kept (a step's images are one bytes list). Every value is checked for the wire type
its field has and for staying inside its message, and varints for fitting 64 bits, so that whatever the bytes, they
are an Example or one line saying they are not.
"""

from __future__ import annotations

import itertools
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import google_crc32c
import numpy as np

from featcache.errors import SourceError

__all__ = ["Record", "iter_records", "masked_crc", "parse_example", "read_record"]

_MASK_DELTA = 0xA282EAD8
_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")


def masked_crc(data: bytes) -> int:
    """TFRecord's masked CRC32C."""
    crc = google_crc32c.value(data)
    return ((crc >> 15 | crc << 17) + _MASK_DELTA) & 0xFFFFFFFF


@dataclass(frozen=True)
class Record:
    """Where a record's data is in its file: ``offset`` of the data (past the header), and its ``length``."""

    offset: int
    length: int


def iter_records(path: Path) -> Iterator[tuple[Record, bytes]]:
    """Every record of a TFRecord file, in order, with its data, checksums checked."""
    try:
        handle = open(path, "rb")
    except FileNotFoundError:
        raise SourceError(f"TFRecord file missing: {path}") from None
    with handle:
        for number in itertools.count():
            start = handle.tell()
            header = handle.read(_HEADER.size)
            if not header:
                return
            yield _read_framed(path, handle, header, start, f"record {number}")


def read_record(path: Path, record: Record) -> bytes:
    """The data of one record, found by ``iter_records`` before, checksums checked again."""
    try:
        with open(path, "rb") as handle:
            start = record.offset - _HEADER.size
            handle.seek(start)
            return _read_framed(path, handle, handle.read(_HEADER.size), start, f"the record at byte {start}")[1]
    except FileNotFoundError:
        raise SourceError(f"TFRecord file missing: {path}") from None


def _read_framed(path: Path, handle, header: bytes, start: int, which: str) -> tuple[Record, bytes]:
    where = f"{path}: {which} (byte {start})"
    if len(header) < _HEADER.size:
        raise SourceError(f"{where}: truncated header")
    length, length_crc = _HEADER.unpack(header)
    if masked_crc(header[:8]) != length_crc:
        raise SourceError(f"{where}: the length's checksum does not match (a damaged record)")
    held = os.fstat(handle.fileno()).st_size - (start + _HEADER.size)
    if length + _FOOTER.size > held:
        raise SourceError(f"{where}: truncated ({max(min(held, length), 0)} of {length} bytes)")
    data = handle.read(length)
    footer = handle.read(_FOOTER.size)
    if len(data) < length or len(footer) < _FOOTER.size:
        raise SourceError(f"{where}: truncated ({len(data)} of {length} bytes)")
    if masked_crc(data) != _FOOTER.unpack(footer)[0]:
        raise SourceError(f"{where}: the data's checksum does not match (a damaged record)")
    return Record(start + _HEADER.size, length), data


def _varint(data: memoryview, position: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if position >= len(data):
            raise ValueError("a varint runs past the end")
        byte = data[position]
        position += 1
        value |= (byte & 0x7F) << shift
        if value >> 64:
            raise ValueError("a varint is longer than 64 bits")
        if byte < 0x80:
            return value, position
        shift += 7


def _fields(data: memoryview) -> Iterator[tuple[int, int, memoryview | int]]:
    """(field number, wire type, value) of a protobuf message: length-delimited values as views, varints as ints."""
    position = 0
    while position < len(data):
        key, position = _varint(data, position)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, position = _varint(data, position)
            yield number, wire, value
        elif wire in (1, 2, 5):  # 64-bit, length-delimited, 32-bit
            size, position = _varint(data, position) if wire == 2 else ({1: 8, 5: 4}[wire], position)
            if position + size > len(data):
                raise ValueError("a field runs past the end")
            yield number, wire, data[position : position + size]
            position += size
        else:
            raise ValueError(f"wire type {wire} is not in an Example")


def _as(wires: tuple[int, ...], wire: int, value: memoryview | int, what: str) -> memoryview | int:
    """``value``, where its wire type is one ``what`` is written with."""
    if wire not in wires:
        raise ValueError(f"{what} has wire type {wire}")
    return value


def _feature(data: memoryview) -> list[bytes] | np.ndarray:
    """A ``Feature``: its bytes list, float list (float32) or int64 list, every value."""
    for kind, wire, value in _fields(data):
        if kind in (1, 2, 3):
            value = _as((2,), wire, value, "a feature's list")
        if kind == 1:  # BytesList: repeated bytes value = 1
            return [bytes(_as((2,), w, v, "a bytes value")) for n, w, v in _fields(value) if n == 1]
        if kind == 2:  # FloatList: repeated float value = 1 (packed, or one float per field)
            parts = [np.frombuffer(_as((2, 5), w, v, "a float value"), dtype="<f4") for n, w, v in _fields(value)
                     if n == 1]  # fmt: skip
            return np.concatenate(parts) if parts else np.zeros(0, np.float32)
        if kind == 3:  # Int64List: repeated int64 value = 1 (packed varints, or one per field)
            values: list[int] = []
            for n, wire, v in _fields(value):
                if n != 1:
                    continue
                _as((0, 2), wire, v, "an int64 value")
                if wire == 0:
                    values.append(v)
                    continue
                position = 0
                while position < len(v):
                    item, position = _varint(v, position)
                    values.append(item)
            return np.array(values, dtype=np.uint64).astype(np.int64)  # two's complement, as protobuf's int64
    return []


def parse_example(data: bytes, where: str = "record") -> dict[str, list[bytes] | np.ndarray]:
    """A serialized ``tf.train.Example`` as ``{feature name: values}``."""
    try:
        features: dict[str, list[bytes] | np.ndarray] = {}
        for number, wire, value in _fields(memoryview(data)):
            if number != 1:  # Example.features
                continue
            for entry_number, entry_wire, entry in _fields(_as((2,), wire, value, "Example.features")):
                if entry_number != 1:  # Features.feature: map<string, Feature>
                    continue
                key, feature = "", memoryview(b"")
                for part, part_wire, item in _fields(_as((2,), entry_wire, entry, "a feature map entry")):
                    if part == 1:
                        key = bytes(_as((2,), part_wire, item, "a feature's name")).decode()
                    elif part == 2:
                        feature = _as((2,), part_wire, item, "a Feature")
                features[key] = _feature(feature)
        return features
    except (ValueError, UnicodeDecodeError) as err:
        raise SourceError(f"{where}: not a tf.train.Example ({err})") from None
