"""Cached targets read in the training process, a batch at a time, by the batch's frame indices.

Reading them in DataLoader workers would send every row (1 MiB for VGGT-1B) through shared memory a second time;
the loader's own transfer then caps target reads at a fraction of what the disk gives (docs/benchmarks.md, stage 3).
The workers decode images; the store is read here, straight into the batch's (pinned, on CUDA) tensor.
"""

from __future__ import annotations

from typing import Any

import torch

from featcache.store import FeatureStore, open_store

__all__ = ["TargetReader"]


class TargetReader:
    def __init__(self, cache: str, camera: str, verify_checksums: bool = True, pin_memory: bool = False) -> None:
        self.camera, self.pin_memory = camera, pin_memory
        self.store: FeatureStore = open_store(cache, verify_checksums=verify_checksums)

    def __call__(self, batch: dict[str, Any]) -> dict[str, Any]:
        """``batch`` with ``targets`` ``[B, Np, D]`` float16: the store's rows of ``batch["index"]``."""
        layout = self.store.layout
        shape = (len(batch["index"]), layout.num_patches, layout.feature_dim)
        targets = torch.empty(shape, dtype=torch.float16, pin_memory=self.pin_memory)
        self.store.targets(self.camera, batch["index"].numpy(), out=targets.numpy())
        return batch | {"targets": targets}
