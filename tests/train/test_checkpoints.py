"""Checkpoints are refused when damaged, naming the file; a used --out is refused unless resumed or overwritten;
resuming checks the tokenizer and the global batch by what they are, and lets the dataset move."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from glad_train import pretrain
from glad_train.errors import CheckpointError, ConfigError
from glad_train.train import prune_checkpoints, read_metrics
from tests.train.conftest import tiny_config

STEP_1 = Path("checkpoints") / "step_00000001"


@pytest.fixture(scope="module")
def one_step(train_store, tmp_path_factory) -> Path:
    """The --out of a 1-step run (of 2): its checkpoint at step 1."""
    out = tmp_path_factory.mktemp("one-step")
    pretrain(tiny_config(train_store, out, steps=2, stop_after=1, batch_size=2))
    return out


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _flip_one_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(("name", "damage", "message"), [
    ("train/__0_0.distcp", _truncate, r"train/__0_0\.distcp is truncated: \d+ bytes, \d+ were written"),
    ("train/__0_0.distcp", _flip_one_byte, r"train/__0_0\.distcp differs from what was written"),
    ("state.pt", _flip_one_byte, r"state\.pt differs from what was written"),
    ("train/.metadata", Path.unlink, r"train/\.metadata is missing"),
    ("manifest.json", Path.unlink, r"has no manifest\.json: its save never finished"),
])
def test_a_damaged_checkpoint_is_refused_naming_the_file(one_step, train_store, tmp_path, name, damage, message):
    checkpoint = tmp_path / "checkpoint"
    shutil.copytree(one_step / STEP_1, checkpoint)
    damage(checkpoint / name)
    with pytest.raises(CheckpointError, match=message):
        pretrain(tiny_config(train_store, tmp_path / "out", steps=2, batch_size=2, resume=str(checkpoint)))


def test_a_used_out_is_refused_unless_resumed_or_overwritten(one_step, train_store, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(one_step, out)
    with pytest.raises(ConfigError, match=r"--out .* is not empty \(checkpoints, metrics\.jsonl\); give --resume"):
        pretrain(tiny_config(train_store, out, steps=2, batch_size=2))
    with pytest.raises(ConfigError, match="give one of them"):
        tiny_config(train_store, out, overwrite=True, resume="latest")
    (out / "notes.txt").write_text("mine")
    (out / "checkpoints" / "step_00000009").mkdir()  # an older run's, which --resume latest would pick
    pretrain(tiny_config(train_store, out, steps=1, batch_size=2, overwrite=True))
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step_00000001"]
    assert [r["step"] for r in read_metrics(out / "metrics.jsonl")] == [1]
    assert (out / "notes.txt").read_text() == "mine"  # only glad-train's own outputs are replaced


def test_resume_checks_the_tokenizer_and_the_global_batch_and_lets_the_dataset_move(
        one_step, train_store, sample_dataset, tokenizer_dir, tmp_path):
    checkpoint = str(one_step / STEP_1)
    with pytest.raises(CheckpointError, match="tokenizer: .* is not the one the checkpoint was trained with"):
        pretrain(tiny_config(train_store, tmp_path / "a", steps=2, batch_size=2, resume=checkpoint,
                             tokenizer=str(tokenizer_dir)))
    with pytest.raises(CheckpointError, match=r"checkpoint 1 x 2 = 2, now 1 x 4 = 4"):
        pretrain(tiny_config(train_store, tmp_path / "b", steps=2, batch_size=4, resume=checkpoint))
    moved = tmp_path / "moved-dataset"
    shutil.copytree(sample_dataset, moved)
    result = pretrain(tiny_config(train_store, tmp_path / "c", steps=2, batch_size=2, resume=checkpoint,
                                  root=str(moved)))
    assert result.steps == 2


def test_prune_keeps_the_newest_and_clears_interrupted_saves(tmp_path):
    folder = tmp_path / "checkpoints"
    for name in ("step_00000001", "step_00000002", "step_00000003", ".step_00000004.writing"):
        (folder / name).mkdir(parents=True)
    removed = prune_checkpoints(tmp_path, keep=2)
    assert sorted(p.name for p in removed) == [".step_00000004.writing", "step_00000001"]
    assert sorted(p.name for p in folder.iterdir()) == ["step_00000002", "step_00000003"]


def test_a_training_state_dcp_cannot_load_is_a_checkpoint_error(one_step, monkeypatch):
    """DCP reports a rank's failure as a CheckpointException, a BaseException that ``except Exception`` misses."""
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint.api import CheckpointException

    from glad_train.train.checkpoint import load_training_state

    def fails(*args, **kwargs):
        raise CheckpointException("rank 0 failed", {0: (RuntimeError("size mismatch for student.align"), [])})

    monkeypatch.setattr(dcp, "load", fails)
    with pytest.raises(CheckpointError, match="cannot load the training state of .*: rank 0: RuntimeError: size "
                       "mismatch for student.align$"):
        layer = torch.nn.Linear(1, 1)
        load_training_state(one_step / "checkpoints" / "step_00000001", layer, torch.optim.AdamW(layer.parameters()))
