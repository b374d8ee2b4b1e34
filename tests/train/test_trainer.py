"""The training skeleton's own promises: a resumed run follows its own --steps, a run with nothing left to do does
nothing, a non-finite step stops the run before it is applied or saved, a failed start leaves --out usable, and the
FSDP units are found by what they are, wherever a wrapper puts them."""

from __future__ import annotations

import math

import pytest
import torch

from glad_train import pretrain
from glad_train.data import load_tokenizer
from glad_train.errors import ConfigError, TrainingDivergedError
from glad_train.model import GladModel, GladOutput, make_student
from glad_train.train import LRSchedule, Trainer
from glad_train.train.parallel import sharded_units
from tests.train.conftest import tiny_config


def test_a_resumed_run_follows_the_schedule_of_its_new_steps(train_store, tmp_path):
    # The tiny preset: peak 1e-3, 5 warm-up steps, cosine to 10 % of the peak.
    pretrain(tiny_config(train_store, tmp_path, steps=10))
    resumed = pretrain(tiny_config(train_store, tmp_path, steps=15, resume="latest"))
    schedule = LRSchedule(15, 5, "cosine", 0.1)
    # A record's lr is the one set for the step after it: step 11's record holds step 12's rate, schedule(11).
    assert [r["step"] for r in resumed.history] == [11, 12, 13, 14, 15]
    assert [r["lr"] for r in resumed.history] == pytest.approx([1e-3 * schedule(k) for k in range(11, 16)])
    assert resumed.history[0]["lr"] > 1e-4 * 1.5  # not held at the 10-step schedule's floor


def test_a_resumed_run_with_nothing_left_stops_before_evaluating_and_exporting(train_store, tmp_path, monkeypatch):
    done = pretrain(tiny_config(train_store, tmp_path, steps=2, val_episodes=1))
    files = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    monkeypatch.setattr(Trainer, "evaluate", lambda self: pytest.fail("evaluated with nothing to do"))
    monkeypatch.setattr(Trainer, "save", lambda self, export=False: pytest.fail("saved with nothing to do"))
    again = pretrain(tiny_config(train_store, tmp_path, steps=2, val_episodes=1, resume="latest"))
    assert (again.steps, again.history) == (2, [])
    assert again.resumed_from == again.checkpoint == done.checkpoint  # the finished run's, not null
    assert again.to_dict()["metrics"] == str(tmp_path / "metrics.jsonl")
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == files


def test_non_finite_targets_stop_the_run_before_the_step_and_before_any_checkpoint(train_store, tmp_path,
                                                                                   monkeypatch):  # fmt: skip
    real = Trainer.on_device

    def poisoned(self, batch):
        moved = real(self, batch)
        if self.state.step == 1:  # the second step's targets: a store that served NaN
            moved["targets"] = torch.full_like(moved["targets"], math.nan)
        return moved

    monkeypatch.setattr(Trainer, "on_device", poisoned)
    with pytest.raises(TrainingDivergedError, match=r"step 2: loss is nan, distill is nan, grad_norm is nan; stopped "
                       r"before its optimizer step, nothing of it saved \(newest checkpoint: .*step_00000001\)"):
        pretrain(tiny_config(train_store, tmp_path, steps=3, checkpoint_every=1))
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["step_00000001"]


@pytest.mark.parametrize(("option", "value", "message"), [
    ("distill_weight", math.nan, "--distill-weight must be a finite number, got nan"),
    ("lr", math.inf, "--lr must be a finite number, got inf"),
    ("val_episodes", math.nan, "--val-episodes must be a finite number, got nan"),
    ("clip_grad", -1.0, "--clip-grad must be > 0, got -1.0"),
    ("warmup_steps", -5, "--warmup-steps must be >= 0, got -5"),
])  # fmt: skip
def test_numeric_options_are_checked(train_store, tmp_path, option, value, message):
    with pytest.raises(ConfigError, match=message):
        tiny_config(train_store, tmp_path, **{option: value})


def test_a_failed_start_leaves_the_out_folder_usable(train_store, tmp_path):
    with pytest.raises(ConfigError):
        pretrain(tiny_config(train_store, tmp_path, steps=1, report_to="tensorboard", tokenizer=str(tmp_path / "no")))
    assert not (tmp_path / "metrics.jsonl").exists()
    assert pretrain(tiny_config(train_store, tmp_path, steps=1)).steps == 1  # not refused as "not empty"


def test_a_run_failing_at_its_first_step_leaves_no_empty_metrics_file(train_store, tmp_path, monkeypatch):
    def fails(self, **batch):
        raise RuntimeError("out of memory")

    monkeypatch.setattr(GladModel, "forward", fails)
    with pytest.raises(RuntimeError, match="out of memory"):
        pretrain(tiny_config(train_store, tmp_path, steps=1))
    assert not (tmp_path / "metrics.jsonl").exists()


def test_val_episodes_are_checked_before_the_samples_are_read_and_shown_as_a_count(train_store, tmp_path,
                                                                                  monkeypatch):  # fmt: skip
    import importlib

    recipe = importlib.import_module("glad_train.train.recipes.pretrain")  # the package re-exports a function so named
    monkeypatch.setattr(recipe, "load_tokenizer", lambda *a: pytest.fail("read on with a bad --val-episodes"))
    with pytest.raises(ConfigError, match=r"^--val-episodes 4 leaves no training episodes \(the dataset has 4\)$"):
        pretrain(tiny_config(train_store, tmp_path, steps=1, val_episodes=4))


def test_out_naming_a_file_is_refused_in_one_line(train_store, tmp_path):
    (tmp_path / "taken").write_text("")
    with pytest.raises(ConfigError, match="--out .*taken is a file; give a folder"):
        pretrain(tiny_config(train_store, tmp_path / "taken", steps=1))


def test_fsdp_units_are_found_by_type_under_a_lora_wrapper():
    from peft import LoraConfig, get_peft_model

    tokenizer = load_tokenizer(None)
    model = GladModel(make_student("tiny", None, tokenizer.size, tokenizer.pad_id), teacher_dim=8)
    plain = [type(unit).__name__ for unit in sharded_units(model)]
    backbone = model.student.language_model
    towers = model.student.vision_backbone
    assert plain == ["Block"] * (len(towers.featurizer.blocks) + len(towers.fused_featurizer.blocks)) + [
        "LlamaDecoderLayer"] * len(backbone.model.layers)
    model.student.language_model = get_peft_model(backbone, LoraConfig(r=4, target_modules=["q_proj", "v_proj"]))
    assert [type(unit).__name__ for unit in sharded_units(model)] == plain  # at other paths now, the same units


def test_the_objectives_terms_are_named_once():
    output = GladOutput(*(torch.tensor(float(i)) for i in range(4)))
    assert list(output.terms()) == ["loss", "action_ce", "distill", "action_accuracy"]
    assert GladOutput.loss_terms() == ("loss", "action_ce", "distill")
