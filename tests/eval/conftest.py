"""Fixtures of the evaluation tests: a tiny post-trained export made from the tests' own store, as ``make demo``
makes its policy (a sample dataset, the tiny teacher and latent action model extracted, post-training)."""

from __future__ import annotations

from pathlib import Path

import pytest

TOP = "observation.images.top"
WINDOW = 12


@pytest.fixture(scope="session")
def tiny_export(tmp_path_factory, lam_config_file) -> Path:
    """A post-trained export of the tiny student: 2 steps of post-training on a 3-episode dataset."""
    from featcache.runner import ExtractOptions, extract
    from featcache.sample import write_sample_dataset
    from featcache.sources import SourceSpec
    from featcache.teachers.registry import resolve_teacher
    from glad_train import PosttrainConfig
    from glad_train.train import posttrain

    root = tmp_path_factory.mktemp("eval-export")
    dataset = write_sample_dataset(root / "dataset", lengths=[14, 13], cameras={TOP: "video"}, image_size=(48, 64))
    store = root / "store.zarr"
    teachers = (resolve_teacher("vggt-tiny", random_init=True, seed=1, grid=(16, 16)),
                resolve_teacher("univla-lam", config=lam_config_file, random_init=True, seed=2, lam_window=WINDOW))
    for teacher in teachers:
        extract(SourceSpec(root=str(dataset), cameras=(TOP,)), teacher,
                ExtractOptions(out=str(store), frames_per_shard=8, progress=False))  # fmt: skip
    config = PosttrainConfig(cache=str(store), out=str(root / "run"), steps=2, batch_size=2, progress=False,
                             plot=False, lora_rank=4, decoder_width=64, dataset_name="libero_spatial")  # fmt: skip
    result = posttrain(config)
    return Path(result.checkpoint)
