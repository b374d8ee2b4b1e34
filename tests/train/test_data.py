"""Pairing: every image with exactly its own frame's target; refusing stores made from something else."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from featcache.errors import MissingRowsError
from featcache.sources import SourceSpec, open_source
from glad_train.data import (
    BinnedActions,
    Collate,
    ColumnCodes,
    EpochBatchSampler,
    GladDataset,
    LatentActions,
    PairedSpec,
    StudentView,
    TargetReader,
    frames_of,
    load_tokenizer,
    make_loader,
    open_paired,
    split_episodes,
)
from glad_train.errors import DataMismatchError
from tests.train.conftest import CAMERA_OFFSET, CODES_COLUMN, TOP, WRIST, frame_codes, write_index_store

TOKENIZER = load_tokenizer(None)


def _dataset(store, camera, episodes=None, root=None, actions=None):
    paired = open_paired(str(store), root=root, camera=camera)
    episodes = list(range(len(paired.info.episodes))) if episodes is None else episodes
    actions = actions or BinnedActions("action", TOKENIZER.bins_start, (-1.0,) * 7, (1.0,) * 7)
    spec = PairedSpec(paired.root, paired.cache, camera, StudentView())
    return GladDataset(spec, frames_of(paired.info, episodes), TOKENIZER, actions), paired


@pytest.mark.parametrize("camera", [TOP, WRIST])
def test_every_item_carries_its_own_frames_target(index_store, camera):
    data, paired = _dataset(index_store, camera)
    assert len(data) == paired.info.num_frames == 19
    for i in range(len(data)):
        item = data[i]
        assert item["index"] == i
        assert item["target"].shape == (16, 8) and item["target"].dtype == torch.float16
        assert torch.all(item["target"] == i + CAMERA_OFFSET[camera])


@pytest.mark.parametrize("camera", [TOP, WRIST])
def test_batches_read_in_the_training_process_pair_targets_by_index(index_store, camera):
    data, paired = _dataset(index_store, camera)
    data.with_targets = False
    loader = make_loader(data, EpochBatchSampler(len(data), 4, seed=3), Collate(TOKENIZER.pad_id))
    reader = TargetReader(paired.cache, camera, array="features")
    seen = []
    for batch in loader:
        assert "targets" not in batch
        batch = reader(batch)
        for index, target in zip(batch["index"].tolist(), batch["targets"], strict=True):
            assert torch.all(target == index + CAMERA_OFFSET[camera])
            seen.append(index)
    assert len(seen) == 16 and len(set(seen)) == 16


def test_an_episode_subset_pairs_global_indices(index_store, sample_dataset):
    data, paired = _dataset(index_store, WRIST, episodes=[2])
    episode = paired.info.episodes[2]
    assert list(data.frames) == list(range(episode.start, episode.stop))
    source = open_source(SourceSpec(root=str(sample_dataset)))
    frames = source.frames(WRIST, episode, 0, episode.length)  # PNG frames: decoding is exact
    for position in range(episode.length):
        item = data[position]
        assert item["episode"] == 2 and item["index"] == episode.start + position
        assert torch.all(item["target"] == episode.start + position + CAMERA_OFFSET[WRIST])
        assert torch.equal(item["pixels"], StudentView()(frames[position]))
        assert item["pixels"].shape == (3, 224, 224)
        prompt = TOKENIZER.prompt_ids(episode.tasks[0])
        assert item["input_ids"][: len(prompt)].tolist() == prompt and prompt[0] == TOKENIZER.bos_id
        assert item["input_ids"][-1] == TOKENIZER.eos_id and len(item["input_ids"]) == len(prompt) + 7 + 1


def test_latent_codes_come_from_the_column_of_each_items_frame(train_store, codes_dataset):
    actions = LatentActions(ColumnCodes(CODES_COLUMN), TOKENIZER.act_ids)
    data, _ = _dataset(train_store, TOP, root=str(codes_dataset), actions=actions)
    for i in range(len(data)):
        item = data[i]
        codes = frame_codes(np.array([item["index"]]))[0]
        expected = [TOKENIZER.act_ids[c] for c in codes] + [TOKENIZER.eos_id]
        assert item["input_ids"][-5:].tolist() == expected == item["labels"][-5:].tolist()


def test_batches_from_spawned_workers_stay_paired(index_store):
    data, _ = _dataset(index_store, TOP)
    sampler = EpochBatchSampler(len(data), 4, seed=3)
    loader = make_loader(data, sampler, Collate(TOKENIZER.pad_id), num_workers=1)
    assert loader.multiprocessing_context.get_start_method() == "spawn"
    seen = []
    for batch in loader:
        assert torch.equal(batch["targets"][:, 0, 0].long(), batch["index"])
        assert torch.all(batch["input_ids"][:, 0] == TOKENIZER.bos_id)
        seen += batch["index"].tolist()
    assert len(seen) == 16 and len(set(seen)) == 16


def test_sampler_is_seeded_resumable_and_sharded():
    full = list(EpochBatchSampler(10, 2, seed=1))
    resumed = EpochBatchSampler(10, 2, seed=1)
    resumed.set_position(0, 3)
    assert list(resumed) == full[3:]
    ranks = [list(EpochBatchSampler(10, 2, seed=1, rank=r, world_size=2)) for r in (0, 1)]
    assert len(ranks[0]) == len(ranks[1]) == 2
    assert not set(sum(ranks[0], [])) & set(sum(ranks[1], []))
    other_epoch = EpochBatchSampler(10, 2, seed=1)
    other_epoch.set_position(1)
    assert list(other_epoch) != full


def test_split_takes_the_last_episodes():
    assert split_episodes(4, 1) == ([0, 1, 2], [3])
    assert split_episodes(4, 0.5) == ([0, 1], [2, 3])
    assert split_episodes(4, 0) == ([0, 1, 2, 3], [])


def test_a_store_of_another_dataset_is_refused(train_store, other_dataset):
    with pytest.raises(DataMismatchError, match="fingerprint") as info:
        open_paired(str(train_store), root=str(other_dataset))
    assert "frames: store 19, dataset 20" in str(info.value)


def test_an_unknown_camera_is_refused(train_store):
    with pytest.raises(DataMismatchError, match="no camera 'observation.images.side'"):
        open_paired(str(train_store), camera="observation.images.side")


def test_a_store_never_completed_serves_nothing(sample_dataset, tiny_teacher, tmp_path):
    store = write_index_store(tmp_path / "partial.zarr", sample_dataset, tiny_teacher, publish=False, skip_shard=2)
    with pytest.raises(MissingRowsError, match="never been completed"):
        open_paired(str(store))


def test_a_missing_row_raises_on_read(index_store):
    data, _ = _dataset(index_store, TOP)
    data.frames = np.array([0, 19])  # 19 is past the last frame
    assert data[0]["index"] == 0
    with pytest.raises(Exception, match="19"):
        data[1]
