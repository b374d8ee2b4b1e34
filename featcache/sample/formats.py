"""The sample dataset in every layout featcache reads, so each reader can be tried without a download: LeRobot
v3.0 (lerobot's own writer), v2.1 and v2.0 (as lerobot 0.3 wrote them) and RLDS (as TFDS writes it). The same
scripted episodes in each: the frames, states, actions and tasks depend only on the seed."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from featcache.errors import BadInputError
from featcache.sample.dataset import (
    DEFAULT_LENGTHS,
    check_sample_options,
    prepare_empty_root,
    write_sample_dataset,
)
from featcache.sample.episodes import sample_episodes
from featcache.sample.lerobot_v2 import write_v2_episodes
from featcache.sample.rlds import write_rlds_episodes

__all__ = ["SAMPLE_FORMATS", "write_sample"]

RLDS_NAME = "featcache_sample"


def _lerobot_v2(version: str) -> Callable[..., Path]:
    def write(root: Path, lengths: list[int], cameras: dict[str, str], image_size: tuple[int, int], seed: int,
              fps: int) -> Path:  # fmt: skip
        return write_v2_episodes(root, version, sample_episodes(lengths, list(cameras), image_size, seed), cameras, fps)

    return write


def _rlds(root: Path, lengths: list[int], cameras: dict[str, str], image_size: tuple[int, int], seed: int,
          fps: int) -> Path:  # fmt: skip
    return write_rlds_episodes(root, sample_episodes(lengths, list(cameras), image_size, seed), list(cameras), RLDS_NAME)


def _lerobot_v3(root: Path, lengths: list[int], cameras: dict[str, str], image_size: tuple[int, int], seed: int,
                fps: int) -> Path:  # fmt: skip
    return write_sample_dataset(root, lengths=lengths, cameras=cameras, image_size=image_size, seed=seed, fps=fps)


SAMPLE_FORMATS: dict[str, Callable[..., Path]] = {
    "lerobot-v3.0": _lerobot_v3,
    "lerobot-v2.1": _lerobot_v2("v2.1"),
    "lerobot-v2.0": _lerobot_v2("v2.0"),
    "rlds": _rlds,
}


def write_sample(root: str | Path, format: str = "lerobot-v3.0", *, episodes: int = 4,
                 cameras: Mapping[str, str] | None = None, image_size: tuple[int, int] = (96, 128), seed: int = 0,
                 fps: int = 10) -> Path:  # fmt: skip
    """Write the sample dataset to ``root`` (absent or empty) in ``format`` (one of ``SAMPLE_FORMATS``)."""
    if format not in SAMPLE_FORMATS:
        raise BadInputError(f"--format must be one of {', '.join(SAMPLE_FORMATS)}, got {format!r}")
    root = Path(root)
    checked_cameras, checked_size = check_sample_options(episodes, cameras, image_size)
    lengths = [DEFAULT_LENGTHS[index % len(DEFAULT_LENGTHS)] for index in range(episodes)]
    if format != "lerobot-v3.0":
        prepare_empty_root(root)
    return SAMPLE_FORMATS[format](root, lengths, checked_cameras, checked_size, seed, fps)
