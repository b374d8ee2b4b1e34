"""Sequential decoding gives exactly the frames lerobot's own per-item access gives; bad datasets are named."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from featcache.errors import SourceError
from featcache.sources import SourceSpec, open_source, resolve_source
from featcache.sources.registry import dataset_presets
from tests.helpers import lerobot_frames


def test_describes_episodes_cameras_and_storage(sample_dataset):
    info = open_source(SourceSpec(root=str(sample_dataset))).info
    assert [e.length for e in info.episodes] == [5, 3, 7, 4]
    assert [e.start for e in info.episodes] == [0, 5, 8, 15]
    assert info.num_frames == 19
    assert info.camera_storage == {"observation.images.top": "video", "observation.images.wrist": "image"}
    episode_index, frame_index = info.frame_indices()
    assert episode_index.tolist()[4:9] == [0, 1, 1, 1, 2]
    assert frame_index.tolist()[4:9] == [4, 0, 1, 2, 0]
    assert all(e.tasks for e in info.episodes)


@pytest.mark.parametrize("camera", ["observation.images.top", "observation.images.wrist"])
def test_sequential_frames_equal_lerobot_items(sample_dataset, camera):
    source = open_source(SourceSpec(root=str(sample_dataset)))
    episode = source.info.episodes[2]
    ours = source.frames(camera, episode, 2, 7)
    assert ours.shape == (5, 64, 80, 3) and ours.dtype == np.uint8
    np.testing.assert_array_equal(ours, lerobot_frames(sample_dataset, camera, list(range(10, 15))))


def test_h264_video_is_read_like_av1(tmp_path):
    from featcache.sample import write_sample_dataset

    root = write_sample_dataset(tmp_path / "h264", lengths=[4, 6], cameras={"observation.images.top": "video"},
                                image_size=(48, 64), vcodec="h264")
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.top"]["info"]["video.codec"] == "h264"
    source = open_source(SourceSpec(root=str(root)))
    ours = source.frames("observation.images.top", source.info.episodes[1], 1, 6)
    np.testing.assert_array_equal(ours, lerobot_frames(root, "observation.images.top", list(range(5, 10))))


def test_fingerprint_is_stable_and_depends_on_the_episodes(sample_dataset):
    first = open_source(SourceSpec(root=str(sample_dataset))).info
    again = open_source(SourceSpec(root=str(sample_dataset))).info
    assert first.fingerprint == again.fingerprint and first.fingerprint.startswith("sha256:")
    assert len(set(first.episode_fingerprints)) == 4


def test_unknown_camera_is_named(sample_dataset):
    with pytest.raises(SourceError, match=r"unknown camera observation\.images\.side .* has: observation\.images\.top"):
        open_source(SourceSpec(root=str(sample_dataset), cameras=("observation.images.side",)))


def test_a_folder_that_is_not_a_dataset_is_named(tmp_path):
    with pytest.raises(SourceError, match=f"{tmp_path} is not a LeRobot dataset"):
        open_source(SourceSpec(root=str(tmp_path)))
    with pytest.raises(SourceError, match="dataset folder not found"):
        open_source(SourceSpec(root=str(tmp_path / "nothing")))


@pytest.mark.parametrize(("version", "message"), [
    ("v1.6", r"LeRobot v1\.6 dataset; featcache reads v2\.0, v2\.1 and v3\.0.*convert_dataset_v1_to_v2"),
    ("v4.0", r"LeRobot v4\.0 dataset; this featcache reads v2\.0, v2\.1 and v3\.0"),  # newer: not read as v3.0
])  # fmt: skip
def test_a_dataset_of_another_layout_version_is_refused_saying_what_to_do(sample_dataset, tmp_path, version, message):
    other = tmp_path / "other"
    shutil.copytree(sample_dataset / "meta", other / "meta")
    info = json.loads((other / "meta" / "info.json").read_text())
    (other / "meta" / "info.json").write_text(json.dumps(info | {"codebase_version": version}))
    with pytest.raises(SourceError, match=message):
        open_source(SourceSpec(root=str(other)))


def test_presets_name_bridge_and_libero_and_options_override_them():
    presets = dataset_presets()
    assert {"bridge", "libero"} <= set(presets)
    assert resolve_source("libero").repo_id == "HuggingFaceVLA/libero"
    spec = resolve_source("bridge", root="/data/bridge", cameras=("observation.images.image_1",))
    assert spec.root == "/data/bridge" and spec.cameras == ("observation.images.image_1",)
    assert spec.repo_id == presets["bridge"].repo_id
    with pytest.raises(SourceError, match="unknown dataset preset 'droid'"):
        resolve_source("droid")
