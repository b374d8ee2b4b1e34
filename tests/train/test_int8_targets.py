"""Training on int8 targets: glad-train reads an int8 store as float16 rows, its losses close to the float16 store's
on the same batches; a run started on one dtype does not resume on the other."""

from __future__ import annotations

import pytest

from featcache.convert import convert_store
from glad_train import pretrain
from glad_train.train import read_metrics
from tests.train.conftest import tiny_config


@pytest.fixture(scope="module")
def int8_store(train_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("int8") / "train-int8.zarr"
    convert_store(train_store, out, "int8", array="features")
    return out


def test_training_on_int8_targets_gives_the_float16_runs_losses(train_store, int8_store, tmp_path):
    runs = {}
    for name, store in (("float16", train_store), ("int8", int8_store)):
        result = pretrain(tiny_config(store, tmp_path / name, steps=3))
        assert result.trains_on["targets"]["encoding"] == name  # the run says what its targets are
        runs[name] = [(r["loss"], r["distill"]) for r in read_metrics(tmp_path / name / "metrics.jsonl") if "loss" in r]
    assert len(runs["int8"]) == 3
    for (loss16, distill16), (loss8, distill8) in zip(runs["float16"], runs["int8"]):
        assert distill8 == pytest.approx(distill16, rel=2e-3) and loss8 == pytest.approx(loss16, rel=2e-3)
        assert distill8 != distill16  # the targets are not the same bytes


def test_a_run_on_float16_targets_does_not_resume_on_int8(train_store, int8_store, tmp_path):
    from glad_train.errors import CheckpointError

    pretrain(tiny_config(train_store, tmp_path / "run", steps=1))
    with pytest.raises(CheckpointError, match=r"layout.dtype"):
        pretrain(tiny_config(int8_store, tmp_path / "run", steps=2, resume="latest"))


def test_the_trainer_reads_half_the_bytes_and_decodes_them_as_the_store_does(int8_store):
    import numpy as np
    import torch

    from featcache.store import open_store
    from glad_train.data import TargetReader

    camera = "observation.images.top"
    reader = TargetReader(str(int8_store), camera, array="features")
    batch = reader({"index": torch.tensor([3, 0, 11])})
    assert batch["targets"].dtype == torch.int8 and batch["targets"].shape[-1] == 128 + 2
    decoded = reader.decode(batch["targets"])
    served = open_store(int8_store).targets(camera, [3, 0, 11])
    assert decoded.dtype == torch.float16 and decoded.shape == served.shape
    np.testing.assert_allclose(decoded.float().numpy(), served.astype(np.float32), rtol=2e-3, atol=2e-3)
