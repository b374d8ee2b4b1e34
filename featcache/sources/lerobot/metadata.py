"""A LeRobot dataset's metadata, read from the files lerobot writes, as one interface for both layouts:

* v3.0: ``meta/info.json`` and ``meta/episodes/chunk-*/file-*.parquet`` (the ``stats/`` columns left out), read with
  pyarrow as lerobot's own ``LeRobotDatasetMetadata`` reads them;
* v2.0 and v2.1 (which lerobot 0.6.1 refuses): ``meta/info.json`` and ``meta/episodes.jsonl``, one parquet per
  episode and one mp4 per episode and camera (``DatasetMetadataV2``), its episode table synthesised as lerobot's
  ``convert_dataset_v21_to_v30`` makes it: episodes in index order, ``dataset_from_index`` the running row count,
  each video starting at 0 in its own file. The converter copies rows and stream-copies videos, so the frames read
  through either are the same.

Why not lerobot's class: importing lerobot imports torch, datasets and transformers, 3-4 s on this machine, paid by
every ``featcache run`` with nothing to do and by every worker process. The rows are the same as lerobot's
(``tests/sources/test_metadata.py`` compares them, and the fingerprints made of them, on real datasets). Hub
datasets are still downloaded by lerobot; their cached copy is then read here.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from featcache.errors import SourceError

__all__ = ["SUPPORTED_VERSION", "VERSION", "DatasetMetadata", "DatasetMetadataV2", "read_metadata"]

SUPPORTED_VERSION = "v3.0"
VERSION = re.compile(r"^v?(\d+)\.(\d+)")  # a codebase version (v3.0) or a hub tag naming one
STATS = Path("meta") / "stats.json"

EPISODES_DIR = Path("meta") / "episodes"
INFO = Path("meta") / "info.json"
REQUIRED_INFO = ("codebase_version", "fps", "features", "data_path", "video_path")


def _refuse(where: Path | str, key: str, value: Any, wanted: str) -> SourceError:
    return SourceError(f"{where}: field {key!r} is {value!r}, not {wanted}")


def _whole(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _check_info(root: Path, info: dict[str, Any], required: tuple[str, ...], layout: str) -> None:
    """The fields of ``info.json`` every read needs, and its ``fps`` a rate."""
    missing = [key for key in required if key not in info]
    if missing:
        raise SourceError(f"{root / INFO} lacks {', '.join(missing)}: not a LeRobot {layout} dataset's")
    fps = info["fps"]
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not 0 < fps < float("inf"):
        raise _refuse(root / INFO, "fps", fps, "a positive number of frames per second")


@dataclass(frozen=True)
class DatasetMetadata:
    root: Path
    info: dict[str, Any]
    episodes: tuple[dict[str, Any], ...] = field(repr=False)  # one row per episode, by episode_index

    @classmethod
    def read(cls, root: Path, info: dict[str, Any]) -> DatasetMetadata:
        """``info`` is ``meta/info.json``, already checked to be a v3.0 dataset's."""
        _check_info(root, info, REQUIRED_INFO, "v3.0")
        paths = sorted((root / EPISODES_DIR).glob("*/*.parquet"))
        if not paths:
            return cls(root, info, ())
        try:
            table = pa.concat_tables([pq.read_table(path) for path in paths], promote_options="default")
        except Exception as err:  # pyarrow's errors for corrupt files vary by what is broken
            # pyarrow's messages span lines (thrift's, then its own): one line, as every error here.
            detail = " ".join(str(err).split())
            raise SourceError(f"cannot read LeRobot dataset {root}: its episode metadata: {detail}") from None
        kept = [name for name in table.column_names if not name.startswith("stats/")]
        rows = table.select(kept).to_pandas().sort_values("episode_index").to_dict("records")
        return cls(root, info, tuple(rows)).checked_templates()

    def checked_templates(self) -> DatasetMetadata:
        """Itself, once every path its templates yield (every episode's data file and videos) is known to be in the
        dataset's folder."""
        for episode in range(len(self.episodes)):
            self.data_file(episode)
            for camera in self.video_keys:
                self.video_file(episode, camera)
        return self

    lerobot_reads = True  # lerobot 0.6.1 reads this layout itself (training reads rows through it)

    @property
    def features(self) -> dict[str, dict[str, Any]]:
        return self.info["features"]

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    @property
    def codebase_version(self) -> str:
        return str(self.info["codebase_version"])

    @property
    def camera_keys(self) -> list[str]:
        return [key for key, feature in self.features.items() if feature["dtype"] in ("video", "image")]

    @property
    def video_keys(self) -> list[str]:
        return [key for key, feature in self.features.items() if feature["dtype"] == "video"]

    def _episode(self, index: int) -> dict[str, Any]:
        if not 0 <= index < len(self.episodes):
            raise SourceError(f"{self.root}: no episode {index} (the dataset has {len(self.episodes)})")
        return self.episodes[index]

    def _fill(self, key: str, **fields: Any) -> Path:
        """Path template ``key`` of info.json filled in: a path inside the dataset's folder, or refused. Checked by
        its words, not by resolving links: a hub cache's files are links to blobs outside the snapshot folder."""
        template = self.info[key]
        if not isinstance(template, str):
            raise _refuse(self.root / INFO, key, template, "a path template")
        try:
            relative = Path(template.format(**fields))
        except (KeyError, IndexError, ValueError, AttributeError) as err:
            raise SourceError(f"{self.root / INFO}: cannot fill the path template {template!r} ({err})") from None
        if relative.is_absolute() or os.path.normpath(relative).split(os.sep)[0] == os.pardir:
            raise SourceError(f"{self.root / INFO}: its {key} template {template!r} yields {relative}, outside the "
                              f"dataset folder {self.root}: refused (a dataset's files are its own)")  # fmt: skip
        return relative

    def data_file(self, episode: int) -> Path:
        """The parquet file holding ``episode``'s rows, relative to the root."""
        row = self._episode(episode)
        return self._fill("data_path", chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])

    def video_file(self, episode: int, camera: str) -> Path:
        """The video file holding ``episode``'s frames of ``camera``, relative to the root."""
        row = self._episode(episode)
        return self._fill("video_path", video_key=camera, chunk_index=row[f"videos/{camera}/chunk_index"],
                          file_index=row[f"videos/{camera}/file_index"])  # fmt: skip

    def check_files(self, cameras: tuple[str, ...]) -> None:
        """Refuse, naming it, a missing file of ``cameras`` (v3.0: a few large files, named when decoded)."""

    def check_episode(self, episode: int) -> None:
        """Refuse an episode whose rows are not what the metadata says (v3.0: the episode table's index ranges were
        checked against each other when the source was opened)."""

    def tasks(self) -> dict[int, str]:
        """``task_index`` → task (``meta/tasks.parquet``: one row per task, the task its pandas index)."""
        table = pq.read_table(self.root / "meta" / "tasks.parquet").to_pandas()
        return {int(row.task_index): str(task) for task, row in table.iterrows()}

    def stats(self) -> dict[str, dict[str, Any]]:
        """Per feature, statistics over the dataset (``min``, ``max``; v3.0 and v2.0 also ``mean``, ``std``, and
        v3.0 ``q01``/``q99``): ``meta/stats.json`` as lerobot writes it, else what the layout keeps per episode."""
        path = self.root / STATS
        if path.is_file():
            return json.loads(path.read_text())
        return self._episode_stats()

    def _episode_stats(self) -> dict[str, dict[str, Any]]:
        return {}


REQUIRED_INFO_V2 = ("codebase_version", "fps", "features", "data_path")
EPISODES_JSONL = Path("meta") / "episodes.jsonl"
DEFAULT_CHUNKS_SIZE = 1000


def _numbered_jsonl(path: Path) -> list[tuple[int, Any]]:
    """The rows of a JSON-lines file with their line numbers."""
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise SourceError(f"{path} is missing: not a LeRobot v2.x dataset's metadata") from None
    rows = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rows.append((number, json.loads(line)))
        except json.JSONDecodeError as err:
            raise SourceError(f"{path}, line {number}: not JSON ({err.msg})") from None
    return rows


def _jsonl(path: Path) -> list[Any]:
    return [row for _, row in _numbered_jsonl(path)]


def _chunks_size(root: Path, info: dict[str, Any]) -> int:
    """Episodes per chunk folder: ``chunks_size``, lerobot's default where it is unset (or 0)."""
    chunks = info.get("chunks_size") or DEFAULT_CHUNKS_SIZE
    if not _whole(chunks) or chunks < 1:
        raise _refuse(root / INFO, "chunks_size", chunks, "a positive whole number of episodes")
    return chunks


def _episode_entries(path: Path) -> list[dict[str, Any]]:
    """``episodes.jsonl``'s entries, each checked for what is read of it, in episode order."""
    entries = []
    for number, entry in _numbered_jsonl(path):
        where = f"{path}, line {number}"
        if not isinstance(entry, dict):
            raise SourceError(f"{where}: {entry!r} is not an episode's entry (a JSON object)")
        for key in ("episode_index", "length"):
            if key not in entry:
                raise SourceError(f"{where}: field {key!r} is missing")
            if not _whole(entry[key]) or entry[key] < 0:
                raise _refuse(where, key, entry[key], f"a whole number{' of frames' if key == 'length' else ''} "
                                                      "(0 or more)")  # fmt: skip
        tasks = entry.get("tasks")
        if tasks is not None and not (isinstance(tasks, list) and all(isinstance(t, str) for t in tasks)):
            raise _refuse(where, "tasks", tasks, "a list of strings")
        entries.append(entry)
    return sorted(entries, key=lambda entry: entry["episode_index"])


@dataclass(frozen=True)
class DatasetMetadataV2(DatasetMetadata):
    """A LeRobot v2.0 / v2.1 dataset's metadata, with v3.0's interface (``episodes`` rows under v3.0's names)."""

    checked: dict[int, int] = field(default_factory=dict, repr=False, compare=False)  # episode → its rows, once read
    lerobot_reads = False  # lerobot 0.6.1 refuses v2.x: training reads its rows through the source

    @classmethod
    def read(cls, root: Path, info: dict[str, Any]) -> DatasetMetadataV2:
        _check_info(root, info, REQUIRED_INFO_V2, "v2.x")
        chunks, fps = _chunks_size(root, info), float(info["fps"])
        listed = _episode_entries(root / EPISODES_JSONL)
        video_keys = [key for key, feature in info["features"].items() if feature.get("dtype") == "video"]
        if video_keys and not info.get("video_path"):
            raise SourceError(f"{root / 'meta' / 'info.json'} declares video features but no video_path")
        rows, start = [], 0
        for position, entry in enumerate(listed):
            index, length = entry["episode_index"], entry["length"]
            if index != position:
                raise SourceError(f"{root / EPISODES_JSONL}: episode indices are not 0..N-1 (found {index} where "
                                  f"{position} belongs); lerobot's converter refuses such a dataset too")  # fmt: skip
            row = {"episode_index": index, "length": length, "tasks": list(entry.get("tasks") or []),
                   "dataset_from_index": start, "dataset_to_index": start + length,
                   "data/chunk_index": index // chunks, "data/file_index": index}  # fmt: skip
            for camera in video_keys:  # each episode's video starts at 0 in its own file
                row |= {f"videos/{camera}/chunk_index": index // chunks, f"videos/{camera}/file_index": index,
                        f"videos/{camera}/from_timestamp": 0.0, f"videos/{camera}/to_timestamp": length / fps}
            rows.append(row)
            start += length
        return cls(root, info, tuple(rows)).checked_templates()

    def data_file(self, episode: int) -> Path:
        self._episode(episode)
        return self._fill("data_path", episode_chunk=episode // _chunks_size(self.root, self.info), episode_index=episode)

    def video_file(self, episode: int, camera: str) -> Path:
        self._episode(episode)
        return self._fill("video_path", episode_chunk=episode // _chunks_size(self.root, self.info),
                          episode_index=episode, video_key=camera)  # fmt: skip

    def tasks(self) -> dict[int, str]:
        return {int(row["task_index"]): str(row["task"]) for row in _jsonl(self.root / "meta" / "tasks.jsonl")}

    def _episode_stats(self) -> dict[str, dict[str, Any]]:
        """v2.1's ``episodes_stats.jsonl`` aggregated as lerobot aggregates it (``min`` and ``max``)."""
        merged: dict[str, dict[str, Any]] = {}
        for entry in _jsonl(self.root / "meta" / "episodes_stats.jsonl"):
            for feature, values in entry["stats"].items():
                low, high = np.asarray(values["min"], dtype=np.float64), np.asarray(values["max"], dtype=np.float64)
                if feature in merged:
                    low, high = np.minimum(merged[feature]["min"], low), np.maximum(merged[feature]["max"], high)
                merged[feature] = {"min": low, "max": high}
        return {k: {"min": v["min"].tolist(), "max": v["max"].tolist()} for k, v in merged.items()}

    def check_files(self, cameras: tuple[str, ...]) -> None:
        """Every episode's data file, and its video of each of ``cameras``, is there: a missing one is named before
        any work (the other cameras' videos need not be: a hub download fetches the chosen ones only)."""
        videos = [camera for camera in cameras if camera in self.video_keys]
        for row in self.episodes:
            index = row["episode_index"]
            for relative in [self.data_file(index)] + [self.video_file(index, camera) for camera in videos]:
                if not (self.root / relative).is_file():
                    raise SourceError(f"{self.root / relative} is missing (episode {index} of {self.root})")

    def check_episode(self, episode: int) -> None:
        """The episode's parquet holds the rows ``episodes.jsonl`` says, numbered from its first global index (read
        once per process)."""
        if episode in self.checked:
            return
        path, row = self.root / self.data_file(episode), self.episodes[episode]
        try:
            index = pq.read_table(path, columns=["index"]).column("index")
        except FileNotFoundError:
            raise SourceError(f"{path} is missing (episode {episode} of {self.root})") from None
        except Exception as err:  # pyarrow's errors for corrupt files vary by what is broken
            raise SourceError(f"cannot read {path} (episode {episode}): {' '.join(str(err).split())}") from None
        if len(index) != row["length"]:
            raise SourceError(f"{path}: episode {episode} has {len(index)} rows, {EPISODES_JSONL} says {row['length']}")
        if len(index) and index[0].as_py() != row["dataset_from_index"]:
            raise SourceError(f"{path}: episode {episode}'s rows start at index {index[0].as_py()}, its place in the "
                              f"dataset is {row['dataset_from_index']} (the episodes before it hold that many rows)")
        self.checked[episode] = len(index)


def read_metadata(root: Path, info: dict[str, Any], major: int) -> DatasetMetadata:
    """The metadata of the dataset at ``root`` of codebase major version ``major`` (2 or 3)."""
    return (DatasetMetadataV2 if major == 2 else DatasetMetadata).read(root, info)
