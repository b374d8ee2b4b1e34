"""The paper's ablations in the trainer: Pi3's targets picked by --target-array (its teacher logged and kept by a
resume), and early fusion (the head reads the projector's input and feeds back into it by a learned weight)."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from glad_train import pretrain
from glad_train.cli import main
from glad_train.train import load_checkpoint, read_metrics
from tests.train.conftest import tiny_config


@pytest.fixture(scope="module")
def ablation_store(train_store, sample_dataset, tmp_path_factory) -> Path:
    """``train_store`` (VGGT's features) with Pi3's features of the same frames beside them."""
    from featcache.runner import ExtractOptions, extract
    from featcache.sources import SourceSpec
    from featcache.teachers.registry import resolve_teacher

    store = Path(shutil.copytree(train_store, tmp_path_factory.mktemp("ablation") / "s.zarr"))
    teacher = resolve_teacher("pi3-tiny", random_init=True, seed=1, grid=(16, 16))
    extract(SourceSpec(root=str(sample_dataset)), teacher, ExtractOptions(out=str(store), frames_per_shard=4,
                                                                          progress=False))  # fmt: skip
    return store


def test_pi3_targets_train_their_teacher_logged_and_kept_by_a_resume(ablation_store, tmp_path, caplog):
    with caplog.at_level(logging.INFO, logger="glad_train"):
        pretrain(tiny_config(ablation_store, tmp_path / "pi3", steps=2, target_array="pi3_features"))
    assert any("the pi3_features array" in r.message and "teacher pi3-tiny" in r.message for r in caplog.records)
    checkpoint = load_checkpoint(tmp_path / "pi3" / "checkpoints" / "step_00000002")
    assert "'teacher.name': 'pi3-tiny'" in str(checkpoint)  # the targets' teacher, recorded for a resume
    vggt = [r["distill"] for r in read_metrics(tmp_path / "pi3" / "metrics.jsonl") if "distill" in r]
    pretrain(tiny_config(ablation_store, tmp_path / "vggt", steps=2))
    assert vggt != [r["distill"] for r in read_metrics(tmp_path / "vggt" / "metrics.jsonl") if "distill" in r]
    result = CliRunner().invoke(main, ["pretrain", "--cache", str(ablation_store), "--out", str(tmp_path / "pi3"),
                                       "--steps", "3", "--batch-size", "4", "--resume", "latest", "--no-progress",
                                       "--no-plot"])  # fmt: skip
    assert result.exit_code != 0 and "target_array" in result.output, result.output


def test_early_fusion_starts_from_the_unchanged_student_and_learns_its_weight(train_store, tmp_path):
    from glad_train.data import load_tokenizer
    from glad_train.model import make_student
    from glad_train.model.losses import GladModel

    tokenizer = load_tokenizer(None)
    torch.manual_seed(0)
    student = make_student("tiny", None, tokenizer.size, tokenizer.pad_id).eval()
    early = GladModel(student, 128, fusion="early")
    batch = {"pixels": torch.randint(0, 256, (2, 3, 224, 224), dtype=torch.uint8),
             "input_ids": torch.tensor([[1, 40, 41, 42], [1, 43, 44, 45]]),
             "attention_mask": torch.ones(2, 4, dtype=torch.int64), "labels": torch.tensor([[-100, -100, 41, 42]] * 2),
             "targets": torch.randn(2, 256, 128)}  # fmt: skip
    from glad_train.model.univla import pixel_values

    plain = student(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"],
                    pixel_values=pixel_values(batch["pixels"]), labels=batch["labels"])  # fmt: skip
    out = early(**batch)
    assert torch.allclose(out.action_ce, plain.loss)  # weight 0: the projector sees the towers' own features
    out.loss.backward()
    assert early.fusion.weight.grad is not None and early.fusion.weight.grad.abs() > 0
    assert early.fusion.align.net[0].in_features == student.vision_backbone.embed_dim
    pretrain(tiny_config(train_store, tmp_path / "early", steps=3, fusion="early"))
    distill = [r["distill"] for r in read_metrics(tmp_path / "early" / "metrics.jsonl") if "distill" in r]
    assert len(distill) == 3 and all(d > 0 for d in distill)
    export = tmp_path / "early" / "checkpoints" / "step_00000003"
    fusion = torch.load(export / "early_fusion.pt")
    assert {"weight", "back.weight", "align.net.0.weight"} <= fusion.keys() and fusion["weight"] != 0
    from glad_train.errors import ConfigError

    with pytest.raises(ConfigError, match="is an early-fusion student .*its export cannot start another run"):
        pretrain(tiny_config(train_store, tmp_path / "again", steps=1, init_from=str(export)))


def test_early_fusion_is_refused_where_it_cannot_be_honoured(train_store, tmp_path):
    from glad_train.errors import ConfigError

    with pytest.raises(ConfigError, match="early fusion aligns before the LLM"):
        pretrain(tiny_config(train_store, tmp_path / "a", steps=1, fusion="early", align_layer=1))
    result = CliRunner().invoke(main, ["posttrain", "--cache", str(train_store), "--out", str(tmp_path / "p"),
                                       "--fusion", "early"])  # fmt: skip
    assert result.exit_code == 2 and "--fusion early changes the student's forward" in result.output
