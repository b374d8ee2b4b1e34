"""The training loop: the distill loss falls, resume is exact, checkpoints are UniVLA checkpoints that load back
exactly and start new runs, latent actions train, the CLI works and reports errors in one line."""

from __future__ import annotations

import json
import time

import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

from glad_train import PretrainConfig, pretrain
from glad_train.cli import main
from glad_train.errors import CheckpointError, ConfigError
from glad_train.model import load_univla
from glad_train.train import PRETRAIN, Trainer, load_checkpoint, read_metrics
from tests.train.conftest import CODES_COLUMN, tiny_config

PINNED_FIRST_DISTILL = 0.90793  # seed 0, tiny preset, the session train_store


def test_distill_loss_falls(train_store, tmp_path):
    result = pretrain(tiny_config(train_store, tmp_path, steps=30, seed=0))
    distill = [r["distill"] for r in result.history]
    assert len(distill) == 30
    first, last = sum(distill[:5]) / 5, sum(distill[-5:]) / 5
    assert last < 0.6 * first, (first, last)
    ce = [r["action_ce"] for r in result.history]
    assert sum(ce[-5:]) < sum(ce[:5])
    # Seeded: the same run gives the same numbers.
    assert result.history[0]["distill"] == pytest.approx(PINNED_FIRST_DISTILL, rel=1e-3)


def _trained(store, out, **overrides) -> Trainer:
    recipe = Trainer(tiny_config(store, out, **overrides), PRETRAIN)
    try:
        recipe.setup()
        recipe.train()
    finally:
        recipe.cleanup()
    return recipe


def _equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_resume_continues_exactly_as_an_uninterrupted_run(train_store, tmp_path):
    common = dict(steps=6, grad_accum=2, warmup_steps=2)
    whole = pretrain(tiny_config(train_store, tmp_path / "whole", **common))
    first = pretrain(tiny_config(train_store, tmp_path / "parts", stop_after=3, **common))
    assert first.steps == 3
    second = pretrain(tiny_config(train_store, tmp_path / "parts", resume="latest", **common))
    assert second.steps == 6
    losses = [(r["loss"], r["distill"], r["action_ce"], r["lr"]) for r in whole.history]
    resumed = [(r["loss"], r["distill"], r["action_ce"], r["lr"]) for r in first.history + second.history]
    assert resumed == losses  # exact on the CPU
    assert _equal(load_file(f"{whole.checkpoint}/model.safetensors"), load_file(f"{second.checkpoint}/model.safetensors"))
    state = load_checkpoint(second.checkpoint)
    assert state["state"]["step"] == 6 and state["state"]["samples"] == 6 * 2 * 4
    assert {"scheduler", "rng", "config", "state", "split", "world_size", "tokenizer"} <= state.keys()
    steps = [r["step"] for r in read_metrics(tmp_path / "parts" / "metrics.jsonl")]
    assert steps == [1, 2, 3, 4, 5, 6]


def test_a_checkpoint_is_a_univla_checkpoint_that_loads_back_exactly(train_store, tmp_path):
    recipe = _trained(train_store, tmp_path, steps=2, checkpoint_every=1)
    folder = tmp_path / "checkpoints" / "step_00000002"
    assert recipe.result.checkpoint == str(folder)
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "manifest.json", "model.safetensors",
                                                        "state.pt", "train"]
    assert json.loads((folder / "config.json").read_text()) == recipe.model.student.config
    assert _equal(load_univla(folder).state_dict(), recipe.model.student.state_dict())
    state = load_checkpoint(folder)
    assert not any(isinstance(v, torch.Tensor) and v.numel() > 1000 for v in state.values())  # no weights in it
    manifest = json.loads((folder / "manifest.json").read_text())["files"]
    assert sorted(manifest) == ["config.json", "model.safetensors", "state.pt", "train/.metadata",
                                "train/__0_0.distcp"]
    # --checkpoint-every's checkpoints hold the training state, not the export (the 7B's would be 30 GB each).
    assert sorted(p.name for p in (tmp_path / "checkpoints" / "step_00000001").iterdir()) == [
        "config.json", "manifest.json", "state.pt", "train"]


def test_init_from_a_saved_tiny_checkpoint(train_store, tmp_path):
    first = pretrain(tiny_config(train_store, tmp_path / "a", steps=2))
    recipe = Trainer(tiny_config(train_store, tmp_path / "b", steps=1, init_from=first.checkpoint, seed=5), PRETRAIN)
    try:
        recipe.setup()
        assert _equal(recipe.model.student.state_dict(), load_univla(first.checkpoint).state_dict())
        recipe.train()
    finally:
        recipe.cleanup()
    assert recipe.result.steps == 1
    result = CliRunner().invoke(main, ["pretrain", "--cache", str(train_store), "--out", str(tmp_path / "c"),
                                       "--init-from", first.checkpoint, "--steps", "1", "--batch-size", "2",
                                       "--no-progress", "--no-plot"])
    assert result.exit_code == 0, result.output


def test_latent_actions_from_a_column_train_with_a_tokenizer_folder(train_store, codes_dataset, tokenizer_dir,
                                                                    tmp_path):
    result = CliRunner().invoke(main, ["pretrain", "--cache", str(train_store), "--root", str(codes_dataset),
                                       "--action-column", CODES_COLUMN, "--tokenizer", str(tokenizer_dir),
                                       "--out", str(tmp_path), "--steps", "2", "--batch-size", "2", "--no-progress",
                                       "--no-plot"])
    assert result.exit_code == 0, result.output
    state = load_checkpoint(json.loads(result.stdout)["checkpoint"])
    assert state["config"]["action_column"] == CODES_COLUMN and state["action_bounds"] is None


def test_resume_with_other_settings_is_refused(train_store, tmp_path):
    pretrain(tiny_config(train_store, tmp_path, steps=1))
    with pytest.raises(CheckpointError, match="distill_weight"):
        pretrain(tiny_config(train_store, tmp_path, steps=2, resume="latest", distill_weight=0.5))


def test_validation_metrics(train_store, tmp_path):
    result = pretrain(tiny_config(train_store, tmp_path, steps=3, val_episodes=1, distill_loss="cosine",
                                  align_layer=1))
    assert result.validation and result.validation[-1]["step"] == 3
    records = read_metrics(tmp_path / "metrics.jsonl")
    assert [r["split"] for r in records] == ["train"] * 3 + ["val"]
    assert {"loss", "action_ce", "distill", "action_accuracy", "samples_per_s", "lr", "grad_norm"} <= records[0].keys()
    assert load_checkpoint(result.checkpoint)["split"]["val_episodes"] == [3]


def test_cli_pretrain_prints_losses_and_where_it_wrote(train_store, tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["pretrain", "--cache", str(train_store), "--out", str(out), "--steps", "2",
                                       "--batch-size", "2", "--no-progress", "--no-plot"])
    assert result.exit_code == 0, result.output
    printed = json.loads(result.stdout)  # one JSON object: nothing else on stdout
    assert printed["steps"] == 2 and printed["train"]["loss"] > printed["train"]["distill"] > 0
    assert printed["resumed_from"] is None
    assert {k: printed[k] for k in ("checkpoint", "metrics", "loss_curve")} == {
        "checkpoint": str(out / "checkpoints" / "step_00000002"), "metrics": str(out / "metrics.jsonl"),
        "loss_curve": None}


def test_cli_refuses_a_mismatched_store_in_one_line(train_store, other_dataset, tmp_path):
    result = CliRunner().invoke(main, ["pretrain", "--cache", str(train_store), "--root", str(other_dataset),
                                       "--out", str(tmp_path)])
    errors = [line for line in result.output.splitlines() if line.startswith("Error:")]  # besides the stage lines
    assert result.exit_code == 1 and len(errors) == 1
    assert errors[0].startswith("Error: store ") and "fingerprint" in errors[0]
    assert not [line for line in result.output.splitlines() if "Traceback" in line]


def test_cli_refuses_a_grid_the_student_cannot_see(index_store, tmp_path):
    result = CliRunner().invoke(main, ["pretrain", "--cache", str(index_store), "--out", str(tmp_path)])
    errors = [line for line in result.output.splitlines() if line.startswith("Error:")]
    assert result.exit_code == 1 and len(errors) == 1
    assert "4x4 teacher grid" in errors[0] and "--grid 16x16" in errors[0]


@pytest.mark.parametrize("args", [["--help"], ["pretrain", "--help"]])
def test_help(args):
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0 and "Usage" in result.output


def test_config_checks_values():
    with pytest.raises(ConfigError, match="--steps must be >= 1"):
        PretrainConfig(cache="x", steps=0)
    with pytest.raises(ConfigError, match="--optim-preset must be one of default, paper, univla-libero, glad-libero, "
                                          "got 'fast'"):
        PretrainConfig(cache="x", optim_preset="fast")
    with pytest.raises(ConfigError, match="--preset univla-7b starts from UniVLA's checkpoint: give --init-from"):
        PretrainConfig(cache="x", preset="univla-7b", tokenizer="llama2")
    with pytest.raises(ConfigError, match="--shard-size is the hsdp shard group"):
        PretrainConfig(cache="x", strategy="fsdp", shard_size=2)
    assert PretrainConfig(cache="x", action_column="codes").action_mode(store_has_codes=False) == "latent"
    assert PretrainConfig(cache="x").action_mode(store_has_codes=False) == "bins"
    assert PretrainConfig(cache="x").action_mode(store_has_codes=True) == "latent"  # UniVLA's objective
    assert PretrainConfig(cache="x", actions="bins").action_mode(store_has_codes=True) == "bins"
    assert PretrainConfig(cache="x", optim_preset="paper").optim.lr == 5e-7
    assert PretrainConfig(cache="x", lr=3e-4).optim.lr == 3e-4


def test_training_says_what_it_trains_on_and_which_camera_of_several(train_store, tmp_path, caplog):
    started = time.time()
    with caplog.at_level("INFO", logger="glad_train"):
        result = pretrain(tiny_config(train_store, tmp_path / "a", steps=1, batch_size=2, val_episodes=1))
    stages = [r for r in caplog.records if r.name == "glad_train"]
    assert stages[0].created - started < 1.0  # no long silence: the first stage is logged at once
    messages = [r.getMessage() for r in stages]
    for stage in ("pretrain: starting", "store: opening", "dataset: ", "model: the tiny student"):
        assert any(m.startswith(stage) for m in messages), stage
    assert "holds cameras observation.images.top, observation.images.wrist: training on 'observation.images.top', " \
           "the first (choose with --camera)" in caplog.text
    trains_on = result.trains_on
    assert trains_on["camera"] == "observation.images.top"
    assert trains_on["cameras"] == ["observation.images.top", "observation.images.wrist"]
    assert trains_on["train"] == {"episodes": 3, "samples": 15} and trains_on["validation"] == {"episodes": 1,
                                                                                                "samples": 4}
    assert trains_on["actions"] == {"kind": "bins", "bins": 256, "column": "action"}
    assert trains_on["targets"] | {"layer": None} == {"array": "features", "teacher": "vggt-tiny", "layer": None,
                                                      "encoding": "float16"}
    assert "alignment" not in trains_on  # pretraining always aligns
    start_line = next(m for m in messages if m.startswith("training on camera"))
    assert "3 episodes, 15 samples; validation 1 episodes, 4 samples" in start_line
    assert "OpenVLA's 256 bins of dataset column 'action'" in start_line and "float16" in start_line
    caplog.clear()
    with caplog.at_level("INFO", logger="glad_train"):
        chosen = pretrain(tiny_config(train_store, tmp_path / "b", steps=1, batch_size=2,
                                      camera="observation.images.wrist"))
    assert chosen.trains_on["camera"] == "observation.images.wrist" and "choose with --camera" not in caplog.text


def test_a_float_column_read_as_latent_codes_says_to_bin_it(train_store, tmp_path):
    with pytest.raises(ConfigError, match=r"--action-column 'action' .* holds float values, not latent codes .*: "
                       r"continuous actions: add --actions bins$"):
        pretrain(tiny_config(train_store, tmp_path, steps=1, batch_size=2, action_column="action"))
