"""featcache reads a v3.0 dataset's metadata itself (lerobot's import costs seconds): rows, paths and fingerprints
the same as through lerobot's own ``LeRobotDatasetMetadata``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from featcache.sample import append_sample_episodes
from featcache.sources import SourceSpec, open_source
from featcache.sources.lerobot.source import _check_layout, episode_fingerprint
from featcache.sources.lerobot.metadata import DatasetMetadata


def _plain(row: dict) -> str:
    return json.dumps({k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in row.items()}, sort_keys=True,
                      default=lambda value: value.item())  # fmt: skip


@pytest.fixture(scope="module")
def grown_dataset(sample_dataset, tmp_path_factory) -> Path:
    """The sample dataset with two episodes appended: two episode-metadata files."""
    root = Path(shutil.copytree(sample_dataset, tmp_path_factory.mktemp("grown") / "ds"))
    append_sample_episodes(root, [3, 2], seed=4)
    return root


@pytest.mark.parametrize("which", ["sample_dataset", "grown_dataset"])
def test_rows_paths_and_fingerprints_equal_lerobots(which, request):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    root = request.getfixturevalue(which)
    ours = DatasetMetadata.read(root, _check_layout(root)[0])
    theirs = LeRobotDatasetMetadata("local/x", root=root)
    rows = theirs.episodes.select_columns([c for c in theirs.episodes.column_names if not c.startswith("stats/")])
    expected = rows.to_pandas().sort_values("episode_index").to_dict("records")
    assert [_plain(r) for r in ours.episodes] == [_plain(r) for r in expected]
    assert (ours.camera_keys, ours.video_keys, ours.fps) == (theirs.camera_keys, theirs.video_keys, theirs.fps)
    for episode in range(len(expected)):
        assert ours.data_file(episode) == theirs.get_data_file_path(episode)
        for camera in theirs.video_keys:
            assert ours.video_file(episode, camera) == theirs.get_video_file_path(episode, camera)
    cameras = tuple(theirs.video_keys)
    assert [episode_fingerprint(r, cameras) for r in ours.episodes] == [episode_fingerprint(r, cameras) for r in expected]
    assert len(open_source(SourceSpec(root=str(root))).info.episodes) == len(expected)


def test_opening_a_local_dataset_imports_neither_lerobot_nor_torch(sample_dataset):
    import subprocess
    import sys

    code = (
        "import sys; from featcache.sources import SourceSpec, open_source; "
        f"info = open_source(SourceSpec(root={str(sample_dataset)!r})).info; "
        "print(info.num_frames, 'lerobot' in sys.modules, 'torch' in sys.modules)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.split() == ["19", "False", "False"]
