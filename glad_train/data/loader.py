"""Batches: a seeded, rank-sharded, resumable batch order; padding into the student's sequence layout; a DataLoader
with ``spawn`` workers (video decoders do not survive ``fork``) and pinned memory."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from glad_train.constants import IGNORE_INDEX
from glad_train.errors import ConfigError

__all__ = ["EpochBatchSampler", "Collate", "make_loader"]


class EpochBatchSampler(Sampler[list[int]]):
    """Batches of item positions: a fresh seeded permutation each epoch, rank ``r`` of ``w`` taking every ``w``-th.

    Batch ``b`` of all ranks together is the same items whatever ``w``, as long as ``w`` x ``batch_size`` is the
    same, so runs on any number of processes see the same data at every step. With ``drop_last`` (training) every
    rank gets ``len(self)`` full batches, so the ranks step together. Without it (validation) every item is served
    once and a rank may get a smaller last batch or one batch fewer than ``len(self)`` (never an empty one).
    ``set_position(epoch, batch)`` makes the next iteration start at that batch of that epoch, which is what makes a
    resumed run see the same data.
    """

    def __init__(self, num_items: int, batch_size: int, seed: int, rank: int = 0, world_size: int = 1,
                 shuffle: bool = True, drop_last: bool = True, with_epoch: bool = False) -> None:
        self.num_items, self.batch_size, self.seed = num_items, batch_size, seed
        self.with_epoch = with_epoch  # yield (epoch, position) pairs: items that depend on the epoch (augmentation)
        self.rank, self.world_size, self.shuffle, self.drop_last = rank, world_size, shuffle, drop_last
        self.epoch = self.start = 0
        if len(self) == 0:
            raise ConfigError(
                f"{num_items} items cannot make one batch of {batch_size} per process ({world_size} processes); "
                "lower --batch-size or use more episodes"
            )

    def set_position(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    def __len__(self) -> int:
        per_rank = self.num_items // self.world_size if self.drop_last else -(-self.num_items // self.world_size)
        return per_rank // self.batch_size if self.drop_last else -(-per_rank // self.batch_size)

    def __iter__(self) -> Iterator[list[int]]:
        if self.shuffle:
            order = torch.randperm(self.num_items, generator=torch.Generator().manual_seed(self.seed + self.epoch))
        else:
            order = torch.arange(self.num_items)
        mine = order[self.rank :: self.world_size].tolist()
        if self.drop_last:
            mine = mine[: (self.num_items // self.world_size)]
        for b in range(self.start, len(self)):
            batch = mine[b * self.batch_size : (b + 1) * self.batch_size]
            if not batch:  # without drop_last the later ranks hold one item fewer and may run out a batch early
                return
            yield [(self.epoch, i) for i in batch] if self.with_epoch else batch


@dataclass(frozen=True)
class Collate:
    """Items → a batch, as UniVLA's ``PaddedCollatorForActionPrediction`` pads: ``input_ids`` right-padded with
    ``<PAD>``, ``labels`` with ``IGNORE_INDEX``, ``attention_mask`` 0 on the padding. The student splices its image
    tokens in after BOS."""

    pad_id: int

    def __call__(self, items: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
        width = max(len(it["input_ids"]) for it in items)
        input_ids = torch.full((len(items), width), self.pad_id, dtype=torch.int64)
        labels = torch.full((len(items), width), IGNORE_INDEX, dtype=torch.int64)
        attention_mask = torch.zeros((len(items), width), dtype=torch.int64)
        for row, item in enumerate(items):
            length = len(item["input_ids"])
            input_ids[row, :length] = item["input_ids"]
            labels[row, :length] = item["labels"]
            attention_mask[row, :length] = 1
        batch = {
            "pixels": torch.stack([it["pixels"] for it in items]),
            "input_ids": input_ids,
            "attention_mask": attention_mask,
            "labels": labels,
            "index": torch.tensor([it["index"] for it in items], dtype=torch.int64),
            "episode": torch.tensor([it["episode"] for it in items], dtype=torch.int64),
        }
        if "target" in items[0]:
            batch["targets"] = torch.stack([it["target"] for it in items])
        if "box" in items[0]:
            batch["boxes"] = torch.stack([it["box"] for it in items])
        if "actions" in items[0]:
            batch["actions"] = torch.stack([it["actions"] for it in items])
        return batch


def make_loader(dataset: Dataset, sampler: EpochBatchSampler, collate: Collate, num_workers: int = 0,
                pin_memory: bool = False) -> DataLoader:
    """A DataLoader over ``sampler``'s batches. Workers are started with ``spawn`` and kept across epochs."""
    extra: dict[str, Any] = {}
    if num_workers > 0:
        extra = {"multiprocessing_context": "spawn", "persistent_workers": True, "prefetch_factor": 4}
    return DataLoader(dataset, batch_sampler=sampler, collate_fn=collate, num_workers=num_workers,
                      pin_memory=pin_memory, **extra)
