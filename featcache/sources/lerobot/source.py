"""LeRobot datasets, v3.0 and (local) v2.0/v2.1: metadata read with pyarrow (``featcache.sources.lerobot.metadata``),
frames decoded with PyAV; hub datasets pinned and downloaded by ``featcache.sources.lerobot.hub``."""

from __future__ import annotations

import json
from dataclasses import replace
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from featcache.errors import SourceError
from featcache.sources.base import DatasetInfo, Episode, FrameSource, SourceSpec
from featcache.sources.content import column_unit
from featcache.sources.decode import decode_png, decode_video_run
from featcache.sources.formats import register_source_format
from featcache.sources.lerobot.hub import (download_pattern, fetch_with_lerobot, has_local_copy, hub_download,
                                           hub_metadata, pin_revision)  # fmt: skip
from featcache.sources.lerobot.metadata import SUPPORTED_VERSION, VERSION, read_metadata
from featcache.spec import fingerprint

__all__ = ["LeRobotSource", "episode_fingerprint"]


def _check_layout(root: Path) -> tuple[dict[str, Any], int]:
    """``info.json`` of a local dataset and its codebase major version (2 or 3), refusing anything else."""
    info_path = root / "meta" / "info.json"
    if not root.is_dir():
        raise SourceError(f"dataset folder not found: {root}")
    if not info_path.is_file():
        raise SourceError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as err:
        raise SourceError(f"{info_path} is not valid JSON: {err}") from None
    version = str(info.get("codebase_version", ""))
    match = VERSION.match(version)
    if not match:
        raise SourceError(f"{info_path} has no readable codebase_version ({version!r})")
    if int(match[1]) > 3:
        raise SourceError(f"{root} is a LeRobot {version} dataset; this featcache reads v2.0, v2.1 and "
                          f"{SUPPORTED_VERSION} (a newer featcache may read it)")  # fmt: skip
    if int(match[1]) < 2:
        raise SourceError(
            f"{root} is a LeRobot {version} dataset; featcache reads v2.0, v2.1 and {SUPPORTED_VERSION}. Convert it "
            "with lerobot 0.3's `python -m lerobot.datasets.v2.convert_dataset_v1_to_v2` (or download a newer release "
            "of the dataset)"
        )
    return info, int(match[1])


def _height_width(feature: dict[str, Any]) -> tuple[int, int]:
    names = feature.get("names")
    names = [str(n).lower() for n in names] if isinstance(names, list) else []
    shape = list(feature["shape"])
    if "height" in names and "width" in names:
        return int(shape[names.index("height")]), int(shape[names.index("width")])
    if len(shape) == 3 and shape[0] in (1, 3, 4) and shape[2] not in (1, 3, 4):  # channels first, as some v2.x hold
        return int(shape[1]), int(shape[2])
    # Without names, lerobot writes [H, W, C] for videos and images alike.
    return int(shape[0]), int(shape[1])


def episode_fingerprint(row: dict[str, Any], cameras: tuple[str, ...]) -> str:
    """What identifies one episode's frames: its place, length, tasks and video spans."""
    keys = ["episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index", "data/file_index"]
    for camera in cameras:
        keys += [f"videos/{camera}/{k}" for k in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
    return fingerprint({k: row.get(k) for k in keys} | {"tasks": list(row.get("tasks") or [])})


class LeRobotSource(FrameSource):
    """Frames of a LeRobot v3.0 dataset, decoded sequentially per episode and camera.

    A hub dataset is pinned first: its revision is resolved to the commit it names now, and everything (metadata,
    ``fetch``, the recorded provenance, ``spec``) uses that commit, so every reader opens the same files.
    """

    def __init__(self, spec: SourceSpec) -> None:
        if spec.root is None and spec.repo_id is None:
            raise SourceError("give a dataset: --dataset NAME, --root DIR or --repo-id ID")
        root = Path(spec.root).expanduser().resolve() if spec.root else None
        repo_id = spec.repo_id or f"local/{root.name}"
        if root is None:
            if not has_local_copy(repo_id):
                spec = replace(spec, revision=pin_revision(repo_id, spec.revision))
            root = hub_metadata(repo_id, spec.revision)
        self.meta = read_metadata(root, *_check_layout(root))
        self.root = root
        self.spec = spec
        self.info = self._describe(repo_id, spec)

    def _describe(self, repo_id: str, spec: SourceSpec) -> DatasetInfo:
        meta = self.meta
        available = list(meta.camera_keys)
        cameras = tuple(spec.cameras) or tuple(available)
        unknown = [c for c in cameras if c not in available]
        if unknown:
            raise SourceError(
                f"unknown camera {', '.join(unknown)} in {self.root}; the dataset has: {', '.join(available) or 'none'}"
            )
        if not cameras:
            raise SourceError(f"{self.root} has no camera features")
        episodes, fingerprints, expected_start = [], [], 0
        for row in self.meta.episodes:
            episode = Episode(
                index=int(row["episode_index"]),
                start=int(row["dataset_from_index"]),
                length=int(row["length"]),
                tasks=tuple(row.get("tasks") or ()),
            )
            if episode.index != len(episodes):
                raise SourceError(f"{self.root}: episode indices are not 0..N-1 in order (found {episode.index})")
            if episode.start != expected_start or int(row["dataset_to_index"]) != episode.stop:
                raise SourceError(
                    f"{self.root}: episode {episode.index} spans frames [{episode.start}, {row['dataset_to_index']}), "
                    f"expected to start at {expected_start}: the episode metadata is inconsistent"
                )
            expected_start = episode.stop
            episodes.append(episode)
            fingerprints.append(episode_fingerprint(row, tuple(meta.video_keys)))
        header = self._header_fingerprint_data()
        return DatasetInfo(
            repo_id=repo_id,
            root=str(self.root),
            revision=spec.revision,
            codebase_version=meta.codebase_version,
            fps=meta.fps,
            cameras=cameras,
            camera_storage={c: "video" if c in meta.video_keys else "image" for c in cameras},
            frame_shapes={c: _height_width(meta.features[c]) for c in cameras},
            episodes=tuple(episodes),
            episode_files=tuple(
                {camera: self._unit_of(camera, episode.index) for camera in meta.camera_keys} for episode in episodes
            ),
            header_fingerprint=fingerprint(header),
            episode_fingerprints=tuple(fingerprints),
        )

    def _header_fingerprint_data(self) -> dict[str, Any]:
        features = self.meta.features
        return {
            "codebase_version": self.meta.codebase_version,
            "fps": self.meta.fps,
            "cameras": {c: features[c] for c in self.meta.camera_keys},
        }

    def fetch(self) -> None:
        """Download a hub dataset's data and videos into lerobot's cache (``HF_LEROBOT_HOME/hub``) at the pinned
        commit, through lerobot's own code (v3.0) or huggingface_hub (v2.x: only the chosen cameras' videos); what
        is cached is not fetched again. A ``--root`` copy needs nothing."""
        if self.spec.root is not None:
            return
        if not self.meta.lerobot_reads:  # v2.x: its metadata, data files and the chosen cameras' videos only
            info = self.meta.info
            patterns = ["meta/*", download_pattern(info["data_path"])]
            patterns += [download_pattern(info["video_path"], video_key=c)
                         for c in self.info.cameras if c in self.meta.video_keys]  # fmt: skip
            hub_download(self.info.repo_id, self.spec.revision, patterns)
            return
        fetch_with_lerobot(self.info.repo_id, self.spec.revision)

    def _file_of(self, camera: str, episode: int) -> Path:
        """The file (relative to the root) holding ``camera``'s frames of ``episode``."""
        if camera in self.meta.video_keys:
            return self.meta.video_file(episode, camera)
        return self.meta.data_file(episode)

    def _unit_of(self, camera: str, episode: int) -> str:
        """What ``camera``'s frames of ``episode`` are decoded from (``featcache.sources.content``): its video file,
        or the camera's column of its data file."""
        relative = str(self._file_of(camera, episode))
        return relative if camera in self.meta.video_keys else column_unit(relative, camera)

    def column(self, name: str) -> np.ndarray:
        """Data column ``name`` of every frame, ``[num_frames, D]`` float64 by global index."""
        parts, indices = [], []
        for path in sorted((self.root / "data").rglob("*.parquet")):
            names = pq.read_schema(path).names
            if name not in names:
                raise SourceError(f"the dataset at {self.root} has no column {name!r}; {path.name} has "
                                  f"{', '.join(n for n in names if not n.startswith('observation.'))}")  # fmt: skip
            table = pq.read_table(path, columns=["index", name])
            indices.append(table.column("index").to_numpy())
            parts.append(np.asarray(table.column(name).to_pylist(), dtype=np.float64).reshape(table.num_rows, -1))
        if not parts:
            raise SourceError(f"the dataset at {self.root} has no data files")
        index, values = np.concatenate(indices), np.concatenate(parts)
        if not np.array_equal(np.sort(index), np.arange(len(index))):
            raise SourceError(f"the data files of {self.root} do not hold frames 0..{len(index) - 1} once each")
        ordered = np.empty_like(values)
        ordered[index] = values
        return ordered

    def check_files(self) -> None:
        """Refuse, naming it, a missing file of the chosen cameras (``SourceError``): before any work."""
        self.meta.check_files(self.info.cameras)

    def check_episode(self, episode: int) -> None:
        """Refuse an episode whose rows are not what the metadata says (``SourceError`` naming it)."""
        self.meta.check_episode(episode)

    @property
    def lerobot_reads(self) -> bool:
        return self.meta.lerobot_reads

    def _decode(self, camera: str, episode: Episode, first: int, stop: int, what: str) -> np.ndarray:
        if self.info.camera_storage[camera] == "video":
            path = self.root / self._file_of(camera, episode.index)
            row = self.meta.episodes[episode.index]
            start_time = float(row[f"videos/{camera}/from_timestamp"]) + first / self.info.fps
            return decode_video_run(path, start_time, self.info.fps, stop - first, what, first, episode.length)
        return self._image_frames(camera, episode, first, stop, what)

    def _row_values(self, episode: Episode, position: int) -> dict[str, Any]:
        """Every column of the frame's data row, and its ``task``."""
        table = self._episode_rows(episode.index)
        values = {name: table.column(name)[position].as_py() for name in table.column_names}
        values["task"] = self._tasks.get(values.get("task_index"), episode.tasks[0] if episode.tasks else "")
        return values

    def stats(self, column: str) -> dict[str, np.ndarray] | None:
        """The column's entry of the statistics lerobot writes (``meta/stats.json``; v2.1: per episode, merged)."""
        found = self.meta.stats().get(column)
        return {name: np.asarray(value, dtype=np.float64) for name, value in found.items()} if found else None

    @cached_property
    def _tasks(self) -> dict[int, str]:
        return self.meta.tasks()

    @lru_cache(maxsize=4)  # noqa: B019 - one source per worker process, a few episodes at a time
    def _episode_rows(self, episode: int) -> Any:
        """The episode's data rows in frame order, without the image columns (their frames are decoded apart)."""
        path = self.root / self.meta.data_file(episode)
        names = [n for n in pq.read_schema(path).names if n not in self.meta.camera_keys]
        try:
            table = pq.read_table(path, columns=names, filters=pc.field("episode_index") == episode)
        except Exception as err:  # pyarrow's errors for corrupt files vary by what is broken
            raise SourceError(f"cannot read {path} (episode {episode}): {' '.join(str(err).split())}") from None
        return table.sort_by("frame_index")

    def _image_frames(self, camera: str, episode: Episode, first: int, stop: int, what: str) -> np.ndarray:
        path = self.root / self._file_of(camera, episode.index)
        try:
            table = pq.read_table(
                path,
                columns=[camera, "frame_index"],
                filters=(pc.field("episode_index") == episode.index)
                & (pc.field("frame_index") >= first)
                & (pc.field("frame_index") < stop),
            )
        except FileNotFoundError:
            raise SourceError(f"data file missing: {path} ({what})") from None
        except Exception as err:  # pyarrow's errors for corrupt files vary by what is broken
            raise SourceError(f"cannot read {path} ({what}): {err}") from None
        table = table.sort_by("frame_index")
        if table.num_rows != stop - first:
            raise SourceError(f"{path}: {what}: has {table.num_rows} of the {stop - first} frames asked for")
        images = table.column(camera).to_pylist()
        return np.stack([decode_png(image["bytes"], f"{path}: {what}") for image in images])


def _is_lerobot(root: Path) -> bool:
    return (root / "meta" / "info.json").is_file()


# The default format: it also opens a hub dataset, and words the refusal of a folder no format claims.
register_source_format("lerobot", _is_lerobot, LeRobotSource)
