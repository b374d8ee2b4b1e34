"""Cached targets read in the training process, a batch at a time, by the batch's frame indices.

Reading them in DataLoader workers would send every row (1 MiB for VGGT-1B) through shared memory a second time;
the loader's own transfer then caps target reads at a fraction of what the disk gives (docs/benchmarks.md, stage 3).
The workers decode images; the store is read here, straight into the batch's (pinned, on CUDA) tensor. An int8
store's rows are read as stored (codes and scales, half the bytes) and decoded after the copy to the device.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from featcache import FeatureStore, open_store

__all__ = ["TargetReader"]


class TargetReader:
    def __init__(self, cache: str, camera: str, verify_checksums: bool = True, pin_memory: bool = False, *,
                 array: str) -> None:  # fmt: skip
        self.camera, self.pin_memory = camera, pin_memory
        self.store: FeatureStore = open_store(cache, verify_checksums=verify_checksums, array=array)
        self.encoding, self.state = self.store.layout.encoding, self.store.book.encoding_state(camera)

    def __call__(self, batch: dict[str, Any]) -> dict[str, Any]:
        """``batch`` with ``targets``: the store's rows of ``batch["index"]`` as stored (``[B, Np, D]`` float16, or of
        an int8 store ``[B, Np, D + 2]`` int8), for ``decode`` once on the device."""
        layout = self.store.layout
        dtype = getattr(torch, np.dtype(layout.stored_dtype).name)
        targets = torch.empty((len(batch["index"]), *layout.stored_row_shape), dtype=dtype, pin_memory=self.pin_memory)
        self.store.targets(self.camera, batch["index"].numpy(), out=targets.numpy(), encoded=True)
        return batch | {"targets": targets}

    def decode(self, targets: torch.Tensor) -> torch.Tensor:
        """``__call__``'s targets, moved, as ``[B, Np, D]`` float16 on their device."""
        return self.encoding.decode_torch(targets, self.state)
