"""What every caller needs of a dataset, whatever its format: its episodes and cameras (``DatasetInfo``), frames
decoded in order, its rows and columns as training reads them, and their statistics (``FrameSource``)."""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from functools import cached_property
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

import numpy as np

from featcache.errors import SourceError
from featcache.spec import fingerprint

__all__ = ["Episode", "DatasetInfo", "FrameSource", "Segment", "SourceSpec", "segments"]


@dataclass(frozen=True)
class Episode:
    index: int
    start: int  # global index of the episode's first frame
    length: int
    tasks: tuple[str, ...] = ()

    @property
    def stop(self) -> int:
        return self.start + self.length


@dataclass(frozen=True)
class DatasetInfo:
    repo_id: str
    root: str
    revision: str | None
    codebase_version: str
    fps: float
    cameras: tuple[str, ...]
    camera_storage: dict[str, str]  # camera → "video" | "image"
    episodes: tuple[Episode, ...]
    header_fingerprint: str  # fps, codebase version, camera features
    episode_fingerprints: tuple[str, ...] = field(repr=False, default=())
    frame_shapes: dict[str, tuple[int, int]] = field(default_factory=dict, compare=False)  # camera → (height, width)
    # Per episode, camera → what its frames are decoded from (``featcache.sources.content``): what content checks name.
    episode_files: tuple[dict[str, str], ...] = field(repr=False, compare=False, default=())
    # A unit's file where its name is not its path (an RLDS shard: named without the ``-of-N`` that adding a shard
    # changes).
    unit_files: dict[str, str] = field(repr=False, compare=False, default_factory=dict)

    @property
    def fingerprint(self) -> str:
        return self.fingerprint_of(len(self.episodes))

    def fingerprint_of(self, num_episodes: int) -> str:
        """The fingerprint the dataset had when it held only its first ``num_episodes`` episodes."""
        return fingerprint({"header": self.header_fingerprint, "episodes": list(self.episode_fingerprints[:num_episodes])})

    @property
    def num_frames(self) -> int:
        return self.episodes[-1].stop if self.episodes else 0

    @cached_property
    def _starts(self) -> list[int]:
        return [e.start for e in self.episodes]

    def episode_of(self, index: int) -> Episode:
        """The episode holding global frame ``index`` (not an empty one, which shares its start with the next)."""
        episode = self.episodes[bisect.bisect_right(self._starts, index) - 1]
        while episode.length == 0:
            episode = self.episodes[episode.index + 1]
        return episode

    def frame_indices(self) -> tuple[np.ndarray, np.ndarray]:
        """(episode_index, frame_index) of every global frame index."""
        lengths = np.array([e.length for e in self.episodes], dtype=np.int64)
        episode_index = np.repeat(np.array([e.index for e in self.episodes], dtype=np.int64), lengths)
        starts = np.repeat(np.array([e.start for e in self.episodes], dtype=np.int64), lengths)
        return episode_index, np.arange(self.num_frames, dtype=np.int64) - starts

    def provenance(self) -> dict[str, Any]:
        return {
            "repo_id": self.repo_id,
            "root": self.root,
            "revision": self.revision,
            "codebase_version": self.codebase_version,
            "fps": self.fps,
            "num_episodes": len(self.episodes),
            "num_frames": self.num_frames,
            "fingerprint": self.fingerprint,
            "camera_storage": dict(self.camera_storage),
        }


@dataclass(frozen=True)
class SourceSpec:
    """Where a dataset is; small and picklable, so workers open the source themselves."""

    root: str | None = None
    repo_id: str | None = None
    revision: str | None = None
    cameras: tuple[str, ...] = ()
    format: str | None = None  # a registered format ("rlds": ``root`` must be an RLDS folder); else ``root`` decides

    @classmethod
    def from_provenance(cls, dataset: Any, root: str | None = None) -> SourceSpec:
        """The dataset a store's provenance names (a ``DatasetState``: all its cameras); ``root`` where it moved."""
        return cls(root=root or dataset.root, repo_id=dataset.repo_id, revision=dataset.revision)


class FrameSource(ABC):
    """A dataset opened for reading, of any registered format (``featcache.sources.formats``).

    A format implements the abstract members; the checks every format owes its callers (a frame range inside its
    episode, a row inside the dataset, frames of the size the dataset gives) are made here, once.
    """

    spec: SourceSpec  # what was opened, pinned (a hub dataset: to the commit it names now): what workers reopen
    root: Path  # the folder its files are in, resolved
    info: DatasetInfo
    # How ``frames`` names the size frames must have, in its refusal: where that size comes from in this format.
    declared_shape = "the dataset declares"

    @property
    def lerobot_reads(self) -> bool:
        """Whether lerobot's own ``LeRobotDataset`` reads this dataset's rows (training then reads them through it)."""
        return False

    def fetch(self) -> None:
        """Bring the dataset's files here where they are elsewhere (a hub dataset); a local folder needs nothing."""

    @abstractmethod
    def check_files(self) -> None:
        """Refuse (``SourceError``, naming it) a missing file of the chosen cameras, before any work."""

    @abstractmethod
    def check_episode(self, episode: int) -> None:
        """Refuse (``SourceError``, naming it) an episode whose rows are not what the metadata says."""

    def frame_shape(self, camera: str) -> tuple[int, int]:
        """(height, width) of ``camera``'s frames."""
        return self.info.frame_shapes[camera]

    def frames(self, camera: str, episode: Episode, first: int, stop: int) -> np.ndarray:
        """Frames ``[first, stop)`` of an episode (positions within it) as ``[n, H, W, 3]`` uint8 RGB."""
        if not 0 <= first < stop <= episode.length:
            raise SourceError(f"episode {episode.index} has {episode.length} frames; asked for [{first}, {stop})")
        self.check_episode(episode.index)
        what = f"episode {episode.index}, camera {camera}"
        frames = self._decode(camera, episode, first, stop, what)
        expected = self.frame_shape(camera)
        if frames.shape[1:3] != expected:
            raise SourceError(f"{what}: frames are {frames.shape[1]}x{frames.shape[2]}, {self.declared_shape} "
                              f"{expected[0]}x{expected[1]}")  # fmt: skip
        return frames

    @abstractmethod
    def _decode(self, camera: str, episode: Episode, first: int, stop: int, what: str) -> np.ndarray:
        """``frames``' work once the range is checked: the frames decoded, ``what`` naming them in errors."""

    @abstractmethod
    def column(self, name: str) -> np.ndarray:
        """Numeric column ``name`` of every frame (the actions: ``action``), ``[num_frames, D]`` float64 by global
        index."""

    def row(self, index: int, camera: str) -> dict[str, Any]:
        """Global frame ``index`` as a training item reads it, as lerobot's ``LeRobotDataset[i]`` names it: at least
        ``index``, ``episode_index``, ``frame_index``, ``task`` and the ``action``, with ``camera``'s frame
        (``[H, W, 3]`` uint8 RGB)."""
        if not 0 <= index < self.info.num_frames:
            raise SourceError(f"{self.root}: no frame {index} (the dataset has {self.info.num_frames})")
        episode = self.info.episode_of(index)
        position = index - episode.start
        values = self._row_values(episode, position)
        values[camera] = self.frames(camera, episode, position, position + 1)[0]
        return values

    @abstractmethod
    def _row_values(self, episode: Episode, position: int) -> dict[str, Any]:
        """``row``'s values but the frame, for the frame at ``position`` of ``episode``."""

    @abstractmethod
    def stats(self, column: str) -> dict[str, np.ndarray] | None:
        """Per-dimension statistics of numeric column ``column`` over the dataset (``min``, ``max``, and ``q01``/
        ``q99`` where the format has them), or ``None`` where the dataset holds none."""


@dataclass(frozen=True)
class Segment:
    """Frames ``[first, stop)`` (positions within ``episode``) that fall in one shard."""

    episode: Episode
    first: int
    stop: int


def segments(episodes: tuple[Episode, ...], start: int, stop: int) -> list[Segment]:
    """The episode runs covering global frames ``[start, stop)``."""
    starts = [e.start for e in episodes]
    out = []
    position = bisect.bisect_right(starts, start) - 1
    while start < stop:
        episode = episodes[position]
        end = min(stop, episode.stop)
        if end > start:  # an episode without frames has no run
            out.append(Segment(episode, start - episode.start, end - episode.start))
        start, position = end, position + 1
    return out
