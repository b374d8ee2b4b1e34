"""The sample writer makes LeRobot v3.0 datasets that lerobot itself reads back, deterministically, and can grow."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

from featcache.errors import BadInputError, SourceError
from featcache.sample import ACTION_NAMES, STATE_NAMES, append_sample_episodes, write_sample_dataset

REPO_ID = "featcache/sample-test"
VIDEO_KEY = "observation.images.top"
IMAGE_KEY = "observation.images.wrist"
CAMERAS = {VIDEO_KEY: "video", IMAGE_KEY: "image"}
LENGTHS = [5, 3, 4]
IMAGE_SIZE = (96, 128)


def _write(root: Path, seed: int = 0) -> Path:
    return write_sample_dataset(
        root, lengths=LENGTHS, cameras=CAMERAS, image_size=IMAGE_SIZE, seed=seed, repo_id=REPO_ID
    )


def _read(root: Path) -> LeRobotDataset:
    # torchcodec needs system FFmpeg libraries, which test machines need not have.
    return LeRobotDataset(REPO_ID, root=root, video_backend="pyav")


def _image_camera_frames(dataset: LeRobotDataset) -> np.ndarray:
    return np.stack([dataset[index][IMAGE_KEY].numpy() for index in range(len(dataset))])


def _episode_file_digests(root: Path) -> dict[str, str]:
    """Digests of the files holding episodes: frames, videos and per-episode metadata (not info, stats, tasks)."""
    return {
        path.relative_to(root).as_posix(): hashlib.sha256(path.read_bytes()).hexdigest()
        for folder in ("data", "videos", "meta/episodes")
        for path in (root / folder).rglob("*")
        if path.is_file()
    }


@pytest.fixture(scope="module")
def sample_root(tmp_path_factory) -> Path:
    return _write(tmp_path_factory.mktemp("sample") / "dataset")


def test_metadata_describes_the_episodes_and_cameras(sample_root):
    meta = LeRobotDatasetMetadata(REPO_ID, root=sample_root)

    assert meta.info.codebase_version == "v3.0"
    assert meta.total_frames == sum(LENGTHS)
    assert meta.total_episodes == len(LENGTHS)
    assert meta.video_keys == [VIDEO_KEY]
    assert meta.image_keys == [IMAGE_KEY]
    for key in CAMERAS:
        assert tuple(meta.features[key]["shape"]) == (*IMAGE_SIZE, 3)
        assert meta.features[key]["names"] == ["height", "width", "channels"]
    assert tuple(meta.features["observation.state"]["shape"]) == (len(STATE_NAMES),)
    assert tuple(meta.features["action"]["shape"]) == (len(ACTION_NAMES),)
    assert list(meta.episodes["length"]) == LENGTHS
    assert meta.total_tasks >= 1 and all(isinstance(task, str) and task for task in meta.tasks.index)


def test_frames_read_back_as_images_with_state_action_and_task(sample_root):
    dataset = _read(sample_root)
    assert len(dataset) == sum(LENGTHS)

    for index in (0, LENGTHS[0], len(dataset) - 1):
        item = dataset[index]
        for key in CAMERAS:
            frame = item[key]
            assert tuple(frame.shape) == (3, *IMAGE_SIZE)
            assert float(frame.min()) >= 0.0 and float(frame.max()) <= 1.0
            assert float(frame.std()) > 0.05  # a drawn scene, not a blank frame
        assert tuple(item["observation.state"].shape) == (len(STATE_NAMES),)
        assert tuple(item["action"].shape) == (len(ACTION_NAMES),)
        assert item["task"] in dataset.meta.tasks.index


def test_episodes_move_and_actions_lead_to_the_next_state(sample_root):
    dataset = _read(sample_root)
    first, last = dataset[0], dataset[LENGTHS[0] - 1]
    for key in CAMERAS:
        assert not np.allclose(first[key].numpy(), last[key].numpy(), atol=0.02)
    episode = [dataset[index] for index in range(LENGTHS[0])]
    pose = np.stack([item["observation.state"].numpy()[:6] for item in episode])
    pose_deltas = np.stack([item["action"].numpy()[:6] for item in episode])
    np.testing.assert_allclose(pose_deltas[:-1], np.diff(pose, axis=0), atol=1e-6)
    assert np.abs(pose_deltas).max() > 0.01


def test_the_same_seed_writes_the_same_image_frames(sample_root, tmp_path):
    again = _image_camera_frames(_read(_write(tmp_path / "again")))
    other_seed = _image_camera_frames(_read(_write(tmp_path / "other", seed=1)))

    np.testing.assert_array_equal(again, _image_camera_frames(_read(sample_root)))
    assert not np.array_equal(again, other_seed)


def test_a_non_empty_root_is_refused(tmp_path):
    root = tmp_path / "occupied"
    root.mkdir()
    (root / "something.txt").write_text("keep me")

    with pytest.raises(SourceError, match="not empty"):
        _write(root)
    assert (root / "something.txt").read_text() == "keep me"


def test_an_empty_root_directory_is_accepted(tmp_path):
    root = tmp_path / "empty"
    root.mkdir()

    assert _write(root) == root
    assert LeRobotDatasetMetadata(REPO_ID, root=root).total_frames == sum(LENGTHS)


def test_appending_adds_episodes_and_leaves_existing_files_alone(tmp_path):
    root = _write(tmp_path / "growing")
    old_frames = _image_camera_frames(_read(root))
    old_digests = _episode_file_digests(root)

    append_sample_episodes(root, [4, 2])

    dataset = _read(root)
    assert dataset.meta.total_episodes == len(LENGTHS) + 2
    assert len(dataset) == sum(LENGTHS) + 6
    assert list(dataset.meta.episodes["length"]) == [*LENGTHS, 4, 2]
    new_digests = _episode_file_digests(root)
    assert {name: new_digests[name] for name in old_digests} == old_digests
    assert len(new_digests) > len(old_digests)
    np.testing.assert_array_equal(_image_camera_frames(dataset)[: len(old_frames)], old_frames)
    assert tuple(dataset[len(dataset) - 1][VIDEO_KEY].shape) == (3, *IMAGE_SIZE)


def test_appending_to_a_directory_without_a_dataset_is_refused(tmp_path):
    with pytest.raises(SourceError, match="not a LeRobot dataset"):
        append_sample_episodes(tmp_path, [3])


def test_one_frame_h264_episodes_are_refused_before_anything_is_written(tmp_path):
    root = tmp_path / "h264"

    with pytest.raises(ValueError, match="h264"):
        write_sample_dataset(root, lengths=[3, 1, 3], vcodec="h264")
    assert not root.exists()


@pytest.mark.parametrize("episodes", [0, -1])
def test_too_few_episodes_are_refused_naming_the_option(tmp_path, episodes):
    root = tmp_path / "none"

    with pytest.raises(BadInputError) as caught:
        write_sample_dataset(root, episodes=episodes)
    assert str(caught.value) == f"--episodes must be >= 1, got {episodes}"
    assert not root.exists()


@pytest.mark.parametrize("lengths", [[], [3, 0], [-2]])
def test_empty_or_non_positive_lengths_are_refused_naming_the_option(tmp_path, lengths):
    root = tmp_path / "none"

    with pytest.raises(BadInputError, match=r"^lengths must be a non-empty list of frame counts >= 1, got ") as caught:
        write_sample_dataset(root, lengths=lengths)
    assert "\n" not in str(caught.value)
    assert not root.exists()


@pytest.mark.parametrize("lengths", [[], [2, 0]])
def test_appending_empty_or_non_positive_lengths_is_refused_before_touching_the_dataset(tmp_path, lengths):
    root = _write(tmp_path / "kept")
    digests = _episode_file_digests(root)

    with pytest.raises(BadInputError, match=r"^lengths must be a non-empty list of frame counts >= 1, got "):
        append_sample_episodes(root, lengths)
    assert _episode_file_digests(root) == digests
    assert LeRobotDatasetMetadata(REPO_ID, root=root).total_episodes == len(LENGTHS)


@pytest.mark.parametrize(("image_size", "shown"), [((0, 128), "0x128"), ((96, -4), "96x-4"), ((8, 8), "8x8")])
def test_an_image_size_the_videos_cannot_take_is_refused_naming_the_option(tmp_path, image_size, shown):
    root = tmp_path / "none"

    with pytest.raises(BadInputError) as caught:  # 8x8 killed the process with SIGFPE in the encoder
        write_sample_dataset(root, lengths=[3], image_size=image_size)
    assert str(caught.value) == (f"--image-size must be HEIGHTxWIDTH with both >= 32 (the sample's videos cannot be "
                                 f"smaller), got {shown}")
    assert not root.exists()


def test_writing_video_leaves_the_process_in_normal_scheduling(tmp_path):
    import os

    # Run as root, SVT-AV1 switches the encoding thread to real-time scheduling; the writer must put it back.
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    write_sample_dataset(tmp_path / "ds", lengths=[2], cameras={"observation.images.top": "video"}, image_size=(32, 48))
    assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before
