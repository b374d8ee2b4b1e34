"""Episodes without frames (a recorder that saved an empty one) are episodes with no rows: extraction and
training go on past them, in the middle of a dataset or at its end."""

from __future__ import annotations

import numpy as np

from featcache.sources import SourceSpec, open_source
from featcache.store import open_store
from glad_train.data.dataset import _open_lerobot
from tests.helpers import insert_empty_episode
from tests.reliability.conftest import TOP, WRIST, run_extract


def test_empty_episodes_have_no_rows_and_the_others_the_same_targets(dataset, sample_dataset, tiny_teacher, tmp_path):
    reference = open_store(run_extract(sample_dataset, tiny_teacher, tmp_path / "reference.zarr").store)
    insert_empty_episode(dataset, 1)
    insert_empty_episode(dataset, 5)  # the last
    info = open_source(SourceSpec(root=str(dataset))).info
    assert [e.length for e in info.episodes] == [5, 0, 3, 7, 4, 0]
    summary = run_extract(dataset, tiny_teacher, tmp_path / "s.zarr")
    assert summary.published and not summary.quarantined
    store = open_store(summary.store)
    assert store.episode_index().tolist() == [0] * 5 + [2] * 3 + [3] * 7 + [4] * 4
    for camera in (TOP, WRIST):
        frames = range(store.num_frames)
        assert np.array_equal(store.targets(camera, frames), reference.targets(camera, frames))


def test_training_reads_every_row_past_empty_episodes(dataset):
    insert_empty_episode(dataset, 2)
    insert_empty_episode(dataset, 5)
    rows = _open_lerobot(str(dataset), TOP)
    expected_episodes = [0] * 5 + [1] * 3 + [3] * 7 + [4] * 4
    assert len(rows) == len(expected_episodes)
    for index, episode in enumerate(expected_episodes):
        row = rows[index]
        assert int(row["index"]) == index and int(row["episode_index"]) == episode
