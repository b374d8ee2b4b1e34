"""RLDS datasets as TFDS writes them (OXE ``bridge``, ``modified_libero_rlds``), read without TensorFlow.

A folder holds ``dataset_info.json``, ``features.json`` and the split's TFRecord shards
(``NAME-train.tfrecord-00000-of-00016`` …), one ``tf.train.Example`` per episode (``featcache.sources.rlds.tfrecord``),
nested keys flattened with ``/``: ``steps/observation/<camera>`` a bytes list of the episode's JPEG (or PNG)
frames, ``steps/action``, ``steps/language_instruction``, ``steps/is_first``/``is_last``. Episodes are in TFDS order
(shards in order, records in order), frames in step order, and the global frame index is the running step count.

JPEG frames are decoded as TensorFlow's ``decode_jpeg`` decodes them, which is what the policies trained on these
folders saw: libjpeg-turbo with its fast integer IDCT (Pillow's decoder differs by about one level in 255 on average,
up to 13 on LIBERO frames); PNG frames by Pillow, which is exact. The decoder is part of the dataset's fingerprint, so
a store decoded another way is a changed dataset, refused, never extended.

Opening reads every record once to index the episodes (where each record is, its step count, its instruction); the
index is kept in featcache's cache folder under the shards' names, sizes and mtimes, so later opens read no shard.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import simplejpeg
from PIL import Image

from featcache.cache import cache_dir
from featcache.errors import SourceError
from featcache.sources.base import DatasetInfo, Episode, FrameSource, SourceSpec
from featcache.sources.formats import register_source_format
from featcache.sources.rlds.tfrecord import Record, iter_records, parse_example, read_record
from featcache.spec import fingerprint

__all__ = ["RLDSSource", "is_rlds"]

CODEBASE = "rlds"
STEPS = "steps/"
CAMERA_PREFIX = "steps/observation/"
_SHARD = re.compile(r"^(?P<name>.+)-(?P<split>[a-z]+)\.tfrecord-(?P<index>\d+)-of-(?P<count>\d+)$")
_JPEG_MAGIC, _PNG_MAGIC = b"\xff\xd8\xff", b"\x89PNG"
_IMAGE_MAGIC = (_JPEG_MAGIC, _PNG_MAGIC)
# How frames are decoded, in the dataset's fingerprint: another decoding of the same bytes is other frames.
JPEG_DECODER = "libjpeg-turbo fast integer IDCT (TensorFlow's decode_jpeg)"


def is_rlds(root: Path) -> bool:
    """Whether ``root`` is a TFDS dataset folder (its ``dataset_info.json`` beside TFRecord shards)."""
    return root.is_dir() and (root / "dataset_info.json").is_file() and any(_SHARD.match(p.name) for p in root.iterdir())


def shard_name(path: Path) -> str:
    """A shard's name without its ``-of-N``: what the store's identity and content checks call it, the same when
    a shard is added (``…-00000-of-00002`` and ``…-00000-of-00003`` are one shard, where their bytes are)."""
    return path.name.rpartition("-of-")[0]


def _shards(root: Path, split: str) -> list[Path]:
    found = sorted(((int(m["index"]), int(m["count"]), p) for p in root.iterdir()
                    if (m := _SHARD.match(p.name)) and m["split"] == split), key=lambda entry: entry[0])  # fmt: skip
    if not found:
        raise SourceError(f"{root} holds no TFRecord shards of split {split!r}")
    names = sorted({_SHARD.match(path.name)["name"] for _, _, path in found})
    if len(names) > 1:  # one dataset's shards, counted as one: another's would be served as its episodes
        raise SourceError(f"{root} holds {split} shards of {len(names)} datasets ({', '.join(names)}); an RLDS "
                          "folder holds one dataset's shards")  # fmt: skip
    counts = {count for _, count, _ in found}
    if len(counts) != 1 or [index for index, _, _ in found] != list(range(counts.pop())):
        raise SourceError(f"{root}: the {split} shards are not 00000..N-1 of N, once each (a shard is missing)")
    return [path for _, _, path in found]


@dataclass(frozen=True)
class _Indexed:
    """Where one episode is: its shard, its record, its steps and instruction."""

    shard: str
    record: Record
    steps: int
    task: str


def _index_shard(path: Path) -> list[_Indexed]:
    episodes = []
    for number, (record, data) in enumerate(iter_records(path)):
        example = parse_example(data, f"{path}: record {number}")
        steps = _steps(example, f"{path}: record {number}")
        instruction = example.get("steps/language_instruction") or [b""]
        episodes.append(_Indexed(path.name, record, steps, bytes(instruction[0]).decode(errors="replace")))
    return episodes


def _steps(example: dict[str, Any], where: str) -> int:
    for key in ("steps/is_first", "steps/is_last"):
        if key in example:
            return len(example[key])
    raise SourceError(f"{where}: an RLDS episode has steps/is_first; this record has none")


def _cached_index(root: Path, shards: list[Path]) -> list[list[_Indexed]]:
    """Each shard's episodes, from the cache where the shard is as it was when indexed."""
    cache = cache_dir() / "rlds" / f"{hashlib.sha256(str(root.resolve()).encode()).hexdigest()[:16]}.json"
    try:
        known = json.loads(cache.read_text())
    except (OSError, ValueError):
        known = {}
    index, changed = [], False
    for path in shards:
        found = os.stat(path)
        key = f"{shard_name(path)}:{found.st_size}:{found.st_mtime_ns}"
        if key not in known:
            known[key] = [[e.record.offset, e.record.length, e.steps, e.task] for e in _index_shard(path)]
            changed = True
        index.append([_Indexed(shard_name(path), Record(o, n), s, t) for o, n, s, t in known[key]])
    if changed:
        cache.parent.mkdir(parents=True, exist_ok=True)
        temp = cache.with_name(f"{cache.name}.{os.getpid()}.tmp")
        temp.write_text(json.dumps(known))
        os.replace(temp, cache)
    return index


def _decode_image(data: bytes, what: str) -> np.ndarray:
    try:
        if data.startswith(_JPEG_MAGIC):
            return simplejpeg.decode_jpeg(data, colorspace="RGB", fastdct=True, fastupsample=False)
        with Image.open(io.BytesIO(data)) as image:
            return np.asarray(image.convert("RGB"))
    except Exception as err:  # the decoders' errors for broken bytes vary
        raise SourceError(f"{what}: the image bytes cannot be decoded ({err})") from None


class RLDSSource(FrameSource):
    """Frames of an RLDS folder (``SourceSpec.root``), decoded as TensorFlow decodes them, one episode record at a
    time."""

    declared_shape = "the dataset's first are"

    def __init__(self, spec: SourceSpec, split: str = "train") -> None:
        root = Path(spec.root).expanduser().resolve()
        if not is_rlds(root):
            raise SourceError(f"{root} is not an RLDS folder (TFDS's dataset_info.json beside "
                              "NAME-train.tfrecord-00000-of-N shards)")
        self.root, self.spec = root, spec
        self.shards = _shards(root, split)
        self._files = {shard_name(path): path.name for path in self.shards}
        flat = [episode for shard in _cached_index(root, self.shards) for episode in shard]
        if not flat:
            raise SourceError(f"{root} holds no episodes")
        self._where = flat
        first = self._example(0)
        # Sorted: a protobuf map's order on the wire is the writer's, and the cameras are part of the identity.
        available = sorted(key[len(CAMERA_PREFIX):] for key, values in first.items() if key.startswith(CAMERA_PREFIX)
                           and isinstance(values, list) and values and bytes(values[0][:4]).startswith(_IMAGE_MAGIC))
        cameras = tuple(spec.cameras) or tuple(available)
        unknown = [c for c in cameras if c not in available]
        if unknown or not cameras:
            raise SourceError(f"unknown camera {', '.join(unknown) or '(none)'} in {root}; the dataset has: "
                              f"{', '.join(available) or 'none'}")  # fmt: skip
        episodes, start = [], 0
        for index, where in enumerate(flat):
            episodes.append(Episode(index, start, where.steps, (where.task,) if where.task else ()))
            start += where.steps
        shapes = {c: _decode_image(bytes(first[CAMERA_PREFIX + c][0]), f"{root}: camera {c}").shape[:2]
                  for c in cameras}  # fmt: skip
        try:  # TFDS's own name of the dataset (libero_spatial_no_noops): what UniVLA keys its statistics by
            name = str(json.loads((root / "dataset_info.json").read_text()).get("name") or root.name)
        except (OSError, ValueError, AttributeError):
            name = root.name
        self.info = DatasetInfo(
            repo_id=f"rlds/{name}", root=str(root), revision=None, codebase_version=CODEBASE, fps=0.0,
            cameras=cameras, camera_storage=dict.fromkeys(cameras, "image"), episodes=tuple(episodes),
            # The shards' bytes are the content check's; their names, each episode's place, length and task are the
            # episodes' own fingerprints, so a shard added at the end is growth.
            header_fingerprint=fingerprint({"format": CODEBASE, "cameras": list(available),
                                            "jpeg_decoder": JPEG_DECODER}),
            episode_fingerprints=tuple(fingerprint({"shard": w.shard, "offset": w.record.offset,
                                                    "length": w.record.length, "steps": w.steps, "task": w.task})
                                       for w in flat),
            frame_shapes={c: (int(h), int(w)) for c, (h, w) in shapes.items()},
            episode_files=tuple({c: w.shard for c in available} for w in flat), unit_files=self._files,
        )  # fmt: skip

    @lru_cache(maxsize=2)  # noqa: B019 - one source per worker: a shard task's runs of one episode read it once
    def _example(self, episode: int) -> dict[str, Any]:
        where = self._where[episode]
        path = self.root / self._files[where.shard]
        return parse_example(read_record(path, where.record), f"{path}: episode {episode}")

    def check_files(self) -> None:
        for path in self.shards:
            if not path.is_file():
                raise SourceError(f"{path} is missing")

    def check_episode(self, episode: int) -> None:
        """The record's checksums are checked whenever it is read."""

    def column(self, name: str) -> np.ndarray:
        """``steps/<name>`` of every frame (``action``: the step's action), ``[num_frames, D]`` float64, read
        episode by episode."""
        parts = []
        for episode in self.info.episodes:
            values = self._example(episode.index).get(STEPS + name)
            if not isinstance(values, np.ndarray) or values.size % max(episode.length, 1):
                raise SourceError(f"{self.root}: episode {episode.index} has no numeric steps/{name} of one value "
                                  "per step")  # fmt: skip
            parts.append(values.astype(np.float64).reshape(episode.length, -1))
        return np.concatenate(parts)

    def stats(self, column: str) -> dict[str, np.ndarray]:
        """Computed from ``column`` (a TFDS folder keeps no statistics): ``min``, ``max``, ``mean``, ``std``, and the
        1st and 99th percentiles (``q01``, ``q99``) OpenVLA bins actions between."""
        values = self.column(column)
        return {"min": values.min(0), "max": values.max(0), "mean": values.mean(0), "std": values.std(0),
                "q01": np.quantile(values, 0.01, axis=0), "q99": np.quantile(values, 0.99, axis=0)}  # fmt: skip

    def _row_values(self, episode: Episode, position: int) -> dict[str, Any]:
        """As ``LeRobotSource``'s rows name them: ``index``, ``episode_index``, ``frame_index``, ``task``, and
        ``action`` (the step's)."""
        actions = np.asarray(self._example(episode.index).get("steps/action", np.zeros(0)), dtype=np.float32)
        return {"index": episode.start + position, "episode_index": episode.index, "frame_index": position,
                "task": episode.tasks[0] if episode.tasks else "",
                "action": actions.reshape(episode.length, -1)[position] if actions.size else actions}  # fmt: skip

    def _decode(self, camera: str, episode: Episode, first: int, stop: int, what: str) -> np.ndarray:
        images = self._example(episode.index).get(CAMERA_PREFIX + camera)
        if not isinstance(images, list) or len(images) != episode.length:
            count = len(images) if isinstance(images, list) else 0
            raise SourceError(f"{self.root}: {what}: {count} images for {episode.length} steps")
        return np.stack([_decode_image(bytes(images[i]), f"{self.root}: {what}, step {i}") for i in range(first, stop)])


register_source_format("rlds", is_rlds, RLDSSource)
