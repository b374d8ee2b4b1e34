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


def test_an_init_from_export_is_checked_against_its_manifest_before_loading(one_step, train_store, tmp_path):
    export = tmp_path / "export"
    shutil.copytree(one_step / STEP_1, export)
    _truncate(export / "model.safetensors")
    with pytest.raises(CheckpointError, match=r"model\.safetensors is truncated: \d+ bytes, \d+ were written; "
                       r"start from another checkpoint \(--init-from DIR\)$"):
        pretrain(tiny_config(train_store, tmp_path / "a", steps=1, batch_size=2, init_from=str(export)))
    (export / "manifest.json").unlink()  # no manifest to consult: the reader's failure, still one line
    with pytest.raises(CheckpointError, match=r"has no manifest\.json"):
        pretrain(tiny_config(train_store, tmp_path / "b", steps=1, batch_size=2, init_from=str(export)))
    (export / "state.pt").unlink()  # a folder not glad-train's: read as it is
    with pytest.raises(CheckpointError, match=r"cannot read .*model\.safetensors: "):
        pretrain(tiny_config(train_store, tmp_path / "c", steps=1, batch_size=2, init_from=str(export)))


def test_an_intermediate_checkpoint_as_init_from_says_how_to_continue_it(train_store, tmp_path):
    run = tmp_path / "run"
    pretrain(tiny_config(train_store, run, steps=2, batch_size=2, checkpoint_every=1))
    intermediate = run / STEP_1
    assert not (intermediate / "model.safetensors").exists()
    with pytest.raises(CheckpointError, match=rf"intermediate checkpoint: .*continue that run with --resume "
                       rf"{intermediate}, or start from {run / 'checkpoints' / 'step_00000002'}, "):
        pretrain(tiny_config(train_store, tmp_path / "a", steps=1, batch_size=2, init_from=str(intermediate)))


@pytest.mark.parametrize("failing", ["train", "state.pt", "model.safetensors"])
def test_a_failed_checkpoint_save_is_one_line_naming_the_file_and_leaves_nothing(train_store, tmp_path,
                                                                               monkeypatch, failing):
    import errno

    import glad_train.train.checkpoint as checkpoint

    real_save = torch.save

    def full_disk(obj, path, *args, **kwargs):
        if not isinstance(path, (str, Path)):  # DCP's own serialisation into memory
            return real_save(obj, path, *args, **kwargs)
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    if failing == "train":
        import torch.distributed.checkpoint.filesystem as dcp_files

        def fails(*args, **kwargs):
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(dcp_files, "_write_item", fails)
    elif failing == "state.pt":
        monkeypatch.setattr(checkpoint.torch, "save", full_disk)
    else:
        import glad_train.model.univla.hf_io as hf_io
        monkeypatch.setattr(hf_io, "save_file", lambda tensors, path, *a, **k: full_disk(tensors, path))
    out = tmp_path / "out"
    with pytest.raises(CheckpointError, match=rf"cannot write checkpoint .*step_00000001: writing .*{failing} "
                       r"failed \((rank 0: OSError: \[Errno 28\] )?No space left on device\); nothing of it was kept$"):
        pretrain(tiny_config(train_store, out, steps=1, batch_size=2))
    assert list((out / "checkpoints").iterdir()) == []


def test_a_save_past_the_file_size_limit_is_one_line_and_leaves_nothing(train_store, tmp_path):
    """A real failed write (``ulimit -f``, as a full disk fails it), in a process of its own."""
    import os
    import subprocess
    import sys

    out = tmp_path / "out"
    # The limit from the save on: reading the dataset writes caches of its own.
    script = ("import resource, sys\n"
              "import glad_train.train.trainer as trainer\n"
              "real = trainer.save_checkpoint\n"
              "def limited(*args, **kwargs):\n"
              "    resource.setrlimit(resource.RLIMIT_FSIZE, (65536, resource.RLIM_INFINITY))\n"
              "    return real(*args, **kwargs)\n"
              "trainer.save_checkpoint = limited\n"
              "from glad_train.cli import main\n"
              "sys.argv = ['glad-train'] + sys.argv[1:]\n"
              "main()\n")
    run = subprocess.run([sys.executable, "-c", script, "--log-format", "text", "pretrain", "--cache",
                          str(train_store), "--out", str(out), "--steps", "1", "--batch-size", "2", "--no-progress",
                          "--no-plot"], capture_output=True, text=True, env=os.environ | {"PYTHONPATH": os.getcwd()},
                         timeout=600)  # fmt: skip
    errors = [line for line in run.stderr.splitlines() if line.startswith("Error:")]
    assert run.returncode != 0 and "Traceback" not in run.stderr, run.stderr[-3000:]
    assert len(errors) == 1 and "Error: cannot write checkpoint " in errors[0] and "failed (" in errors[0], errors
    assert not [p for p in (out / "checkpoints").iterdir()]  # nothing half-written, under any name
