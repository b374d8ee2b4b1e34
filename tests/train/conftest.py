"""Fixtures of the training tests: stores over the session's sample dataset (4 episodes: 5, 3, 7, 4 frames)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

TOP, WRIST = "observation.images.top", "observation.images.wrist"
CAMERA_OFFSET = {TOP: 0.0, WRIST: 1000.0}


@pytest.fixture(scope="session")
def train_store(sample_dataset, tiny_teacher, tmp_path_factory) -> Path:
    """A real extraction: the random-weight tiny teacher, pooled 4x4 (Np = 16)."""
    from featcache.runner import ExtractOptions, extract
    from featcache.sources import SourceSpec

    path = tmp_path_factory.mktemp("stores") / "train.zarr"
    extract(SourceSpec(root=str(sample_dataset)), tiny_teacher, ExtractOptions(out=str(path), frames_per_shard=4,
                                                                               progress=False))
    return path


def write_index_store(path: Path, dataset: Path, teacher, publish: bool = True, skip_shard: int | None = None,
                      feature_dim: int = 8) -> Path:
    """A store whose row i holds the value i (+1000 for the wrist camera) everywhere: targets name their frame."""
    from featcache.runner.run import wanted_provenance
    from featcache.sources import SourceSpec, open_source
    from featcache.store import StoreLayout, create_store

    info = open_source(SourceSpec(root=str(dataset))).info
    layout = StoreLayout(cameras=(TOP, WRIST), num_frames=info.num_frames, num_patches=teacher.num_patches,
                         feature_dim=feature_dim, frames_per_shard=4)
    provenance = wanted_provenance(info, teacher, layout)
    episode_index, frame_index = info.frame_indices()
    writer = create_store(path, provenance, episode_index, frame_index)
    for camera in layout.cameras:
        for shard in range(layout.num_shards):
            if shard == skip_shard:
                continue
            start, stop = layout.shard_range(shard)
            rows = np.arange(start, stop, dtype=np.float32)[:, None, None] + CAMERA_OFFSET[camera]
            writer.write_shard(camera, shard, np.broadcast_to(rows, (stop - start, layout.num_patches, feature_dim)))
    if publish:
        writer.publish()
    return path


@pytest.fixture(scope="session")
def index_store(sample_dataset, tiny_teacher, tmp_path_factory) -> Path:
    return write_index_store(tmp_path_factory.mktemp("stores") / "index.zarr", sample_dataset, tiny_teacher)


@pytest.fixture(scope="session")
def other_dataset(tmp_path_factory) -> Path:
    """Same cameras and frame size as the sample dataset, other episodes."""
    from featcache.sample import write_sample_dataset

    return write_sample_dataset(tmp_path_factory.mktemp("datasets") / "other", lengths=[5, 3, 7, 5],
                                cameras={TOP: "video", WRIST: "image"}, image_size=(64, 80))


def tiny_config(store: Path, out: Path, **overrides):
    from glad_train import PretrainConfig

    defaults = dict(cache=str(store), out=str(out), steps=4, batch_size=4, progress=False, plot=False)
    return PretrainConfig(**(defaults | overrides))
