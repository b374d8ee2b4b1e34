"""UniVLA's augmentation wired into training (--image-aug univla, --eval-crop): deterministic, exactly resumable,
the loss's target is the cached target cropped to the image's box, and --eval-crop changes the validation view."""

from __future__ import annotations

import pytest
import torch

from glad_train import PretrainConfig, pretrain
from glad_train.cli import main
from glad_train.config import RESUME_SAFE_FIELDS
from glad_train.data import UniVLAAugment, crop_targets, eval_crop_box
from glad_train.errors import CheckpointError
from glad_train.train import PRETRAIN, Trainer
from tests.train.conftest import tiny_config


def _losses(result):
    return [(r["loss"], r["distill"], r["action_ce"]) for r in result.history]


def test_image_aug_defaults_by_preset_and_is_not_resume_safe():
    assert PretrainConfig(cache="x").image_aug == "none"
    assert PretrainConfig(cache="x", preset="univla-7b", init_from="d", tokenizer="t").image_aug == "univla"
    assert PretrainConfig(cache="x", image_aug="univla").image_aug == "univla"
    assert "image_aug" not in RESUME_SAFE_FIELDS and PretrainConfig(cache="x").eval_crop is False
    from click.testing import CliRunner

    help_text = CliRunner().invoke(main, ["pretrain", "--help"]).output
    assert "--image-aug" in help_text and "--eval-crop" in help_text


def test_augmented_runs_are_deterministic_and_differ_from_unaugmented(train_store, tmp_path):
    a = pretrain(tiny_config(train_store, tmp_path / "a", steps=2, image_aug="univla"))
    b = pretrain(tiny_config(train_store, tmp_path / "b", steps=2, image_aug="univla"))
    plain = pretrain(tiny_config(train_store, tmp_path / "c", steps=2))
    assert _losses(a) == _losses(b)
    assert _losses(a) != _losses(plain)


def test_augmented_resume_equals_an_uninterrupted_run(train_store, tmp_path):
    common = {"steps": 4, "warmup_steps": 2, "image_aug": "univla"}
    whole = pretrain(tiny_config(train_store, tmp_path / "whole", **common))
    first = pretrain(tiny_config(train_store, tmp_path / "parts", stop_after=2, **common))
    second = pretrain(tiny_config(train_store, tmp_path / "parts", resume="latest", **common))
    assert first.steps == 2 and second.steps == 4
    assert _losses(first) + _losses(second) == _losses(whole)  # exact on the CPU
    with pytest.raises(CheckpointError, match="image_aug"):
        pretrain(tiny_config(train_store, tmp_path / "parts", steps=5, resume="latest"))


def _recipe(store, out, **overrides) -> Trainer:
    recipe = Trainer(tiny_config(store, out, **overrides), PRETRAIN)
    recipe.setup()
    return recipe


def test_the_loss_target_is_the_cached_target_cropped_to_the_items_box(train_store, tmp_path):
    recipe = _recipe(train_store, tmp_path, steps=1, image_aug="univla", seed=7)
    try:
        recipe.data.sampler.set_position(0, 0)
        batch = next(iter(recipe.data.loader))
        assert batch["boxes"].shape == (4, 4)
        augment = UniVLAAugment(7)
        for row, index in enumerate(batch["index"].tolist()):
            box, _ = augment.draw(0, index, (224, 224))
            assert batch["boxes"][row].tolist() == pytest.approx(box, abs=0)
        cached = recipe.data.read_targets(batch)["targets"].clone()
        fed = recipe.on_device(batch)["targets"]
        expected = crop_targets(cached, recipe.data.paired.grid, batch["boxes"])
        assert torch.equal(fed, expected) and not torch.equal(fed, cached)
        # The item's own view: the augmentation of the unaugmented image, by (seed, epoch, frame index).
        index = int(batch["index"][0])
        position = int(torch.nonzero(torch.as_tensor(recipe.data.train_data.frames) == index)[0])
        recipe.data.train_data.augment = None
        plain = recipe.data.train_data[position]["pixels"]
        assert torch.equal(batch["pixels"][0], augment(plain, 0, index)[0])
        recipe.data.train_data.augment = augment
        # a new epoch, a new view
        assert not torch.equal(recipe.data.train_data[(1, position)]["pixels"], batch["pixels"][0])
        # A dataset that reads its own targets crops them alike.
        recipe.data.train_data.with_targets, recipe.data.train_data.grid = True, recipe.data.paired.grid
        item = recipe.data.train_data[(0, position)]
        assert torch.equal(item["target"], crop_targets(cached[0], recipe.data.paired.grid, item["box"]))
    finally:
        recipe.cleanup()


def test_eval_crop_changes_the_validation_images_and_targets(train_store, tmp_path):
    plain = _recipe(train_store, tmp_path / "a", steps=1, val_episodes=1)
    cropped = _recipe(train_store, tmp_path / "b", steps=1, val_episodes=1, eval_crop=True)
    try:
        a, b = next(iter(plain.data.val_loader)), next(iter(cropped.data.val_loader))
        assert "boxes" not in a and not torch.equal(a["pixels"], b["pixels"])
        assert torch.equal(b["boxes"], torch.tensor([eval_crop_box()] * len(b["index"]), dtype=torch.float64))
        assert torch.equal(b["pixels"][0], UniVLAAugment(0).eval_view(a["pixels"][0])[0])
        cached = plain.on_device(a)["targets"]
        assert torch.equal(cropped.on_device(b)["targets"], crop_targets(cached, plain.data.paired.grid, b["boxes"]))
        assert plain.evaluate()["distill"] != cropped.evaluate()["distill"]
    finally:
        plain.cleanup()
        cropped.cleanup()
