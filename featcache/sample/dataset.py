"""Writing sample episodes as LeRobot v3.0 datasets, through lerobot's own writer.

Going through ``LeRobotDataset.create``/``resume``, ``add_frame``, ``save_episode`` and ``finalize`` rather than
writing parquet and mp4 files by hand means the datasets have exactly the layout lerobot reads, for whichever
lerobot version is installed. Options are checked before anything is written, so a bad one leaves no half-written
dataset behind.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal, cast

from lerobot.configs import RGBEncoderConfig, rgb_encoder_defaults
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.utils import INFO_PATH

from featcache.errors import BadInputError, SourceError
from featcache.sample.episodes import SampleEpisode, sample_episodes
from featcache.sample.scenes import ACTION_NAMES, STATE_NAMES

__all__ = [
    "DEFAULT_CAMERAS",
    "DEFAULT_LENGTHS",
    "DEFAULT_REPO_ID",
    "CameraStorage",
    "append_sample_episodes",
    "check_sample_options",
    "prepare_empty_root",
    "scheduling_kept",
    "write_sample_dataset",
]

CameraStorage = Literal["video", "image"]

DEFAULT_CAMERAS: Mapping[str, CameraStorage] = {
    "observation.images.top": "video",
    "observation.images.wrist": "video",
}
DEFAULT_LENGTHS: tuple[int, ...] = (12, 9, 15, 7)
DEFAULT_REPO_ID = "featcache/sample"

_ROBOT_TYPE = "featcache_sample_arm"
# Naming the decoder spares lerobot probing for torchcodec, which needs system FFmpeg libraries.
_READ_BACK_VIDEO_BACKEND = "pyav"
_CAMERA_NAMES = ["height", "width", "channels"]


@contextmanager
def scheduling_kept() -> Iterator[None]:
    """Put back this thread's CPU scheduling after encoding: run as root, SVT-AV1 (lerobot's default AV1 encoder)
    leaves the thread that encodes in real-time scheduling (SCHED_FIFO, priority 99), which processes and threads
    started from it inherit, starving everything else on the machine."""
    policy, parameters = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        if (os.sched_getscheduler(0), os.sched_getparam(0)) != (policy, parameters):
            os.sched_setscheduler(0, policy, parameters)


def _record_episodes(dataset: LeRobotDataset, lengths: Sequence[int], seed: int) -> None:
    """Add one scripted episode per length, then finalize: v3.0 parquet files are unreadable without their footer."""
    camera_keys = dataset.meta.camera_keys
    height, width, _ = dataset.meta.features[camera_keys[0]]["shape"]
    episodes = sample_episodes(lengths, camera_keys, (height, width), seed, first=dataset.meta.total_episodes)
    # SVT-AV1 prints some forty lines of settings per video at its default log level; errors only (1), unless the
    # user chose a level. The datasets library would draw a progress bar per episode.
    os.environ.setdefault("SVT_LOG", "1")
    import datasets

    datasets.disable_progress_bars()
    with scheduling_kept():
        _add_episodes(dataset, episodes)
    _remove_empty_folders(Path(dataset.root) / "images")


def _remove_empty_folders(folder: Path) -> None:
    """lerobot's per-camera frame folders, empty once the episodes are encoded: a dataset holds no empty folders."""
    if not folder.is_dir():
        return
    for child in folder.iterdir():
        if child.is_dir():
            _remove_empty_folders(child)
    if not any(folder.iterdir()):
        folder.rmdir()


def _add_episodes(dataset: LeRobotDataset, episodes: Iterable[SampleEpisode]) -> None:
    try:
        for episode in episodes:
            for t in range(episode.length):
                frame = {camera: frames[t] for camera, frames in episode.frames.items()}
                dataset.add_frame(frame | {"observation.state": episode.states[t], "action": episode.actions[t],
                                           "task": episode.task})  # fmt: skip
            # Encoding in this process: lerobot's parallel path starts a process pool per episode.
            dataset.save_episode(parallel_encoding=False)
    finally:
        dataset.finalize()


def _features(cameras: Mapping[str, CameraStorage], image_size: tuple[int, int]) -> dict[str, dict[str, Any]]:
    height, width = image_size
    camera_features = {
        key: {"dtype": storage, "shape": (height, width, 3), "names": _CAMERA_NAMES} for key, storage in cameras.items()
    }
    return {**camera_features, **_state_action_features()}


def _state_action_features() -> dict[str, dict[str, Any]]:
    return {
        "observation.state": {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)},
        "action": {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)},
    }


def _checked_cameras(cameras: Mapping[str, str] | None) -> dict[str, CameraStorage]:
    if cameras is None:
        return dict(DEFAULT_CAMERAS)
    if not cameras:
        raise ValueError("a sample dataset needs at least one camera")
    checked: dict[str, CameraStorage] = {}
    for key, storage in cameras.items():
        if storage not in ("video", "image"):
            raise ValueError(f"camera {key!r}: storage must be 'video' or 'image', got {storage!r}")
        checked[key] = cast(CameraStorage, storage)
    return checked


def _check_episodes(episodes: int) -> None:
    if episodes < 1:
        raise BadInputError(f"--episodes must be >= 1, got {episodes}")


def _checked_lengths(lengths: Sequence[int]) -> list[int]:
    lengths = [int(length) for length in lengths]
    if not lengths or min(lengths) < 1:
        raise BadInputError(f"lengths must be a non-empty list of frame counts >= 1, got {lengths}")
    return lengths


# SVT-AV1, lerobot's default encoder, dies of a floating-point exception (the process, not an error) on frames
# narrower than about 28 pixels; 32 is the smallest size tried here that encodes.
MIN_IMAGE_SIDE = 32


def _checked_image_size(image_size: Sequence[int]) -> tuple[int, int]:
    sizes = tuple(image_size)
    if len(sizes) != 2 or min(sizes) < MIN_IMAGE_SIDE:
        shown = "x".join(str(size) for size in sizes)
        raise BadInputError(f"--image-size must be HEIGHTxWIDTH with both >= {MIN_IMAGE_SIDE} (the sample's videos "
                            f"cannot be smaller), got {shown or 'nothing'}")  # fmt: skip
    height, width = sizes
    return height, width


def _check_codec_fits_lengths(vcodec: str, lengths: Sequence[int]) -> None:
    # lerobot 0.6.1 concatenates episodes into one mp4 and fails with non-monotonic timestamps after a one-frame
    # h264 episode; refusing those up front beats leaving a half-written dataset behind.
    if vcodec == "h264" and min(lengths) < 2:
        raise ValueError(f"lerobot cannot write one-frame episodes as h264 video; got lengths {list(lengths)}")


def check_sample_options(episodes: int, cameras: Mapping[str, str] | None,
                         image_size: Sequence[int]) -> tuple[dict[str, CameraStorage], tuple[int, int]]:  # fmt: skip
    """The cameras and image size checked, with the episode count, before anything is written."""
    _check_episodes(episodes)
    return _checked_cameras(cameras), _checked_image_size(image_size)


def prepare_empty_root(root: Path) -> None:
    if root.exists() and not root.is_dir():
        raise SourceError(f"cannot write a sample dataset to {root}: it is a file, not a directory")
    if root.is_dir():
        if any(root.iterdir()):
            raise SourceError(f"cannot write a sample dataset to {root}: the directory is not empty")
        root.rmdir()  # lerobot creates the root itself and refuses an existing one


def write_sample_dataset(
    root: str | Path,
    *,
    episodes: int = 4,
    lengths: Sequence[int] | None = None,
    cameras: Mapping[str, str] | None = None,
    image_size: tuple[int, int] = (96, 128),
    fps: int = 10,
    seed: int = 0,
    repo_id: str = DEFAULT_REPO_ID,
    vcodec: str | None = None,
) -> Path:
    """Write a procedural LeRobot v3.0 dataset to ``root`` (absent or empty) and return ``root``.

    ``cameras`` maps feature keys to ``"video"`` (mp4) or ``"image"`` (PNG in the parquet files); a key whose last
    dot-separated part contains ``wrist`` gets a wrist-mounted view, every other key an external view of its own.
    ``lengths`` gives frames per episode and overrides ``episodes``; by default lengths cycle through
    ``DEFAULT_LENGTHS``. ``vcodec`` is lerobot's video codec (its default is ``libsvtav1``); with ``"h264"`` every
    episode needs at least two frames. Frames, state, action and tasks depend only on ``seed``.

    Raises ``BadInputError`` if ``episodes`` is below 1, ``lengths`` is empty or holds a length below 1, or
    ``image_size`` is not two sizes of at least 1 (checked even where ``lengths`` makes ``episodes`` unused), and
    ``SourceError`` if ``root`` exists and is not an empty directory.
    """
    root = Path(root)
    _check_episodes(episodes)
    if lengths is None:
        lengths = [DEFAULT_LENGTHS[index % len(DEFAULT_LENGTHS)] for index in range(episodes)]
    checked_lengths = _checked_lengths(lengths)
    checked_size = _checked_image_size(image_size)
    checked_cameras = _checked_cameras(cameras)
    has_video = "video" in checked_cameras.values()
    video_encoder = rgb_encoder_defaults() if vcodec is None else RGBEncoderConfig(vcodec=vcodec)
    if has_video:
        _check_codec_fits_lengths(video_encoder.vcodec, checked_lengths)
    prepare_empty_root(root)
    dataset = LeRobotDataset.create(
        repo_id=repo_id,
        fps=fps,
        features=_features(checked_cameras, checked_size),
        root=root,
        robot_type=_ROBOT_TYPE,
        use_videos=has_video,
        rgb_encoder=video_encoder,
        video_backend=_READ_BACK_VIDEO_BACKEND,
    )
    _record_episodes(dataset, checked_lengths, seed)
    return root


def _check_is_sample(meta: LeRobotDatasetMetadata) -> None:
    for key, feature in _state_action_features().items():
        actual = meta.features.get(key)
        if actual is None or actual["dtype"] != feature["dtype"] or tuple(actual["shape"]) != feature["shape"]:
            raise SourceError(f"{meta.root} is not a sample dataset: feature {key!r} is {actual}, expected {feature}")
    if not meta.camera_keys:
        raise SourceError(f"{meta.root} is not a sample dataset: it has no camera")


def _recorded_video_encoder(meta: LeRobotDatasetMetadata) -> RGBEncoderConfig | None:
    """The encoder the existing videos were made with, so appended videos match them."""
    if not meta.video_keys:
        return None
    return RGBEncoderConfig.from_video_info(meta.features[meta.video_keys[0]].get("info"))


def append_sample_episodes(root: str | Path, lengths: Sequence[int], *, seed: int = 1) -> None:
    """Append scripted episodes to a dataset made by :func:`write_sample_dataset`, through ``LeRobotDataset.resume``.

    lerobot writes the new episodes into new data, video and episode-metadata files, so the existing episodes' files
    stay byte-for-byte the same; ``info.json``, ``stats.json`` and ``tasks.parquet`` are updated.

    Raises ``BadInputError`` if ``lengths`` is empty or holds a length below 1, and ``SourceError`` if ``root`` is
    not a dataset :func:`write_sample_dataset` made.
    """
    root = Path(root)
    checked_lengths = _checked_lengths(lengths)
    if not (root / INFO_PATH).is_file():
        # Without local metadata lerobot would try to download the dataset from the Hub.
        raise SourceError(f"cannot append to {root}: no {INFO_PATH}, so it is not a LeRobot dataset")
    meta = LeRobotDatasetMetadata(DEFAULT_REPO_ID, root=root)
    _check_is_sample(meta)
    video_encoder = _recorded_video_encoder(meta)
    if video_encoder is not None:
        _check_codec_fits_lengths(video_encoder.vcodec, checked_lengths)
    dataset = LeRobotDataset.resume(
        DEFAULT_REPO_ID,
        root=root,
        rgb_encoder=video_encoder,
        video_backend=_READ_BACK_VIDEO_BACKEND,
    )
    _record_episodes(dataset, checked_lengths, seed)
