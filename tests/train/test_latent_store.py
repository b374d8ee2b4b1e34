"""Training on latent actions cached in the store: the same run as with the same codes given as a dataset column,
and a store without them refused with a message that says how to make them."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from glad_train import pretrain
from glad_train.cli import main
from glad_train.errors import ConfigError
from glad_train.train import load_checkpoint, read_metrics
from tests.train.conftest import CODES_COLUMN, TOP, WRIST, frame_codes, tiny_config


def add_codes(store: Path, dataset: Path, codes_of, publish: bool = True) -> None:
    """Write ``codes_of(frames)`` as the store's latent actions, through the writer an extraction uses."""
    from featcache.runner import ExtractOptions
    from featcache.runner.run import store_layout, wanted_provenance
    from featcache.sources import SourceSpec, open_source
    from featcache.store import StoreLock, StoreWriter, prepare_store
    from featcache.teachers.lam import LAMConfig
    from featcache.teachers.lam.spec import LAMSpec

    info = open_source(SourceSpec(root=str(dataset))).info
    spec = LAMSpec("lam-custom", LAMConfig(model_dim=32, latent_dim=8, enc_blocks=1, num_heads=2), window=3,
                   random_init_seed=0)  # fmt: skip
    layout = store_layout(info, spec, ExtractOptions(out=str(store), frames_per_shard=4))
    with StoreLock(store):
        writer = prepare_store(store, wanted_provenance(info, spec, layout), info.frame_indices(),
                               info.fingerprint_of).writer  # fmt: skip
        for camera in (TOP, WRIST):
            for shard in range(layout.num_shards):
                start, stop = layout.shard_range(shard)
                writer.write_shard(camera, shard, codes_of(np.arange(start, stop)).astype(np.uint8))
        if publish:
            StoreWriter(store, "latent_actions").publish()


@pytest.fixture(scope="module")
def codes_store(train_store, codes_dataset, tmp_path_factory) -> Path:
    """``train_store`` with the codes of ``codes_dataset``'s column cached as its latent actions."""
    store = Path(shutil.copytree(train_store, tmp_path_factory.mktemp("codes") / "s.zarr"))
    add_codes(store, codes_dataset, frame_codes)
    return store


def _losses(out: Path) -> list[tuple[float, float, float]]:
    return [(r["loss"], r["action_ce"], r["distill"]) for r in read_metrics(out / "metrics.jsonl")]


def test_a_store_with_latent_actions_trains_on_them_by_default(codes_store, codes_dataset, tmp_path):
    default = pretrain(tiny_config(codes_store, tmp_path / "default", root=str(codes_dataset), steps=1))
    latent = pretrain(tiny_config(codes_store, tmp_path / "latent", root=str(codes_dataset), actions="latent", steps=1))
    assert default.history[0]["action_ce"] == latent.history[0]["action_ce"]  # UniVLA's objective, unasked


def test_training_from_cached_codes_equals_training_from_the_same_codes_as_a_column(codes_store, codes_dataset,
                                                                                   tmp_path):  # fmt: skip
    from_store = pretrain(tiny_config(codes_store, tmp_path / "store", root=str(codes_dataset), actions="latent",
                                      steps=3))  # fmt: skip
    from_column = pretrain(tiny_config(codes_store, tmp_path / "column", root=str(codes_dataset),
                                       action_column=CODES_COLUMN, steps=3))  # fmt: skip
    assert len(from_store.history) == 3
    assert _losses(tmp_path / "store") == _losses(tmp_path / "column")
    other = pretrain(tiny_config(codes_store, tmp_path / "bins", root=str(codes_dataset), actions="bins", steps=3))
    assert _losses(tmp_path / "bins") != _losses(tmp_path / "store")  # the codes do decide the action loss
    assert from_column.history and other.history


def test_a_store_without_latent_actions_is_refused_saying_how_to_make_them(train_store, tmp_path):
    result = CliRunner().invoke(main, ["pretrain", "--cache", str(train_store), "--actions", "latent",
                                       "--out", str(tmp_path)])  # fmt: skip
    errors = [line for line in result.output.splitlines() if line.startswith("Error:")]
    assert result.exit_code == 2 and len(errors) == 1  # bad input: the store cannot give what was asked for
    assert "holds no latent actions" in errors[0] and "--teacher univla-lam" in errors[0]


def test_unpublished_latent_actions_are_refused(train_store, codes_dataset, tmp_path):
    store = Path(shutil.copytree(train_store, tmp_path / "s.zarr"))
    add_codes(store, codes_dataset, frame_codes, publish=False)
    with pytest.raises(Exception, match="latent actions have never been completed"):
        pretrain(tiny_config(store, tmp_path / "out", root=str(codes_dataset), actions="latent", steps=1))


def test_latent_actions_need_no_column():
    from glad_train import PretrainConfig

    assert PretrainConfig(cache="x", actions="latent").action_column is None
    with pytest.raises(ConfigError, match="--steps"):
        PretrainConfig(cache="x", actions="latent", steps=0)


def test_a_resume_refuses_codes_rebuilt_by_another_window(train_store, codes_dataset, tmp_path):
    from glad_train.errors import CheckpointError

    store = Path(shutil.copytree(train_store, tmp_path / "s.zarr"))
    add_codes(store, codes_dataset, frame_codes)
    config = dict(root=str(codes_dataset), actions="latent")
    pretrain(tiny_config(store, tmp_path / "run", steps=1, **config))
    resumed = pretrain(tiny_config(store, tmp_path / "run", steps=2, resume="latest", **config))
    assert resumed.history[-1]["step"] == 2
    attribute = json.loads((store / "zarr.json").read_text())
    _rewrite(attribute, "latent_actions", "window", 5)  # as a rebuild with another window would leave it
    (store / "zarr.json").write_text(json.dumps(attribute))
    with pytest.raises(CheckpointError, match=r"latent actions: .* \(teacher.window\)"):
        pretrain(tiny_config(store, tmp_path / "run", steps=3, resume="latest", **config))


def test_episodes_quarantined_in_the_codes_are_left_out(train_store, codes_dataset, tmp_path):
    from featcache.store import QuarantineEntry, StoreLock, StoreWriter

    store = Path(shutil.copytree(train_store, tmp_path / "s.zarr"))
    add_codes(store, codes_dataset, frame_codes)
    with StoreLock(store):
        StoreWriter(store, "latent_actions").add_quarantine([QuarantineEntry(TOP, 1, "test")])
    result = pretrain(tiny_config(store, tmp_path / "run", steps=1, root=str(codes_dataset), actions="latent"))
    assert load_checkpoint(result.checkpoint)["split"]["train_episodes"] == [0, 2, 3]


def test_a_resume_refuses_features_rebuilt_by_another_teacher(train_store, tmp_path):
    from glad_train.errors import CheckpointError

    store = Path(shutil.copytree(train_store, tmp_path / "s.zarr"))
    pretrain(tiny_config(store, tmp_path / "run", steps=1))
    attribute = json.loads((store / "zarr.json").read_text())
    _rewrite(attribute, "features", "layer", 0)  # another layer's targets
    (store / "zarr.json").write_text(json.dumps(attribute))
    with pytest.raises(CheckpointError, match=r"features: the store's were made otherwise since the checkpoint "
                       r"\(teacher.layer\)"):
        pretrain(tiny_config(store, tmp_path / "run", steps=2, resume="latest"))


def _rewrite(attribute: dict, array: str, field: str, value) -> None:
    """Change a teacher field of an array's provenance as a rebuild would: its digest made anew."""
    from featcache.store.provenance import provenance_digest

    entry = attribute["attributes"]["featcache"]["arrays"][array]
    entry["teacher"][field] = value
    entry["digest"] = provenance_digest(entry)
