"""The recipes: each a ``Recipe`` record of functions that return its parts (``glad_train.train.trainer``).
Post-training composes pretraining's data setup with its own samples."""

from glad_train.train.recipes.posttrain import POSTTRAIN, posttrain
from glad_train.train.recipes.pretrain import PRETRAIN, pretrain

__all__ = ["POSTTRAIN", "PRETRAIN", "posttrain", "pretrain"]
