"""A new recipe is one ``Recipe`` record composed of parts: here one that trains GLaD's alignment head alone, on
pretraining's data and exporter, with the student frozen."""

from __future__ import annotations

import torch

from glad_train.model import GladModel, GladOutput
from glad_train.train import PRETRAIN, Recipe, Trainer
from glad_train.train.recipes.pretrain import build_data, build_student_objective
from tests.train.conftest import tiny_config


def _head_only(cfg, env, data, checkpoint_path):
    def objective(student):
        student.requires_grad_(False)
        return GladModel(student, data.paired.feature_dim, distill_weight=cfg.distill_weight)

    return build_student_objective(cfg, env, checkpoint_path, data.tokenizer, objective)


HEAD_ONLY = Recipe(title="align-head", loss_terms=GladOutput.loss_terms(), build_data=build_data,
                   build_model=_head_only, exporter=PRETRAIN.exporter)  # fmt: skip


def test_a_recipe_composed_of_parts_trains_only_what_its_objective_leaves_trainable(train_store, tmp_path):
    trainer = Trainer(tiny_config(train_store, tmp_path, steps=2), HEAD_ONLY)
    try:
        trainer.setup()
        before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
        result = trainer.train()
    finally:
        trainer.cleanup()
    after = trainer.model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("align.") for k in changed)
    assert result.steps == 2 and (tmp_path / "checkpoints" / "step_00000002" / "model.safetensors").is_file()
