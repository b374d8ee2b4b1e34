"""GLaD pretraining (``glad-train pretrain``): the shared groups as they are."""

from __future__ import annotations

from dataclasses import dataclass

from glad_train.config.base import RunConfig

__all__ = ["PretrainConfig"]


@dataclass(frozen=True)
class PretrainConfig(RunConfig):
    """A GLaD pretraining run: every option is one of the groups every recipe shares (``RunConfig``), on a store of
    Bridge or any dataset."""
