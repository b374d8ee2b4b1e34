"""Memory of a training step, for planning runs: what autograd keeps for the backward pass (measured on any device,
the CPU included, by the bytes of the tensors it saves) and what parameters, gradients and AdamW's state cost per
process under FSDP (counted). ``bench/gpu_train_smoke.py`` puts them together into the plan of docs/training.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import TracebackType

import torch
from torch import nn

from glad_train.model import GladModel
from glad_train.train.parallel import sharded_units

__all__ = ["FsdpMemory", "ParameterCounts", "SavedTensorBytes", "fsdp_memory", "parameter_counts"]

FP32 = 4
ADAMW_MOMENTS = 2  # exp_avg and exp_avg_sq, fp32 like the master weights


class SavedTensorBytes:
    """Inside it, counts the bytes of the tensors autograd saves for the backward pass: the activations a training
    step keeps from its forward until its backward.

    Each storage is counted once, whole (a saved view keeps all of its storage alive); ``model``'s parameters are
    left out (they are counted as parameters). Tensors saved inside ``torch.utils.checkpoint`` regions are not seen
    (the checkpoint's own hooks replace them), so this measures a model without activation checkpointing.
    """

    def __init__(self, model: nn.Module | None = None) -> None:
        self._parameters = {p.untyped_storage().data_ptr() for p in model.parameters()} if model is not None else set()
        self._storages: dict[int, int] = {}
        self._hooks = torch.autograd.graph.saved_tensors_hooks(self._pack, self._unpack)

    def _pack(self, tensor: torch.Tensor) -> torch.Tensor:
        storage = tensor.untyped_storage()
        if storage.data_ptr() not in self._parameters:
            # Saved tensors stay alive until the backward, so no address is reused while this counts.
            self._storages[storage.data_ptr()] = storage.nbytes()
        return tensor

    @staticmethod
    def _unpack(tensor: torch.Tensor) -> torch.Tensor:
        return tensor

    @property
    def bytes(self) -> int:
        return sum(self._storages.values())

    def __enter__(self) -> SavedTensorBytes:
        self._hooks.__enter__()
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 trace: TracebackType | None) -> None:
        self._hooks.__exit__(kind, error, trace)


@dataclass(frozen=True)
class ParameterCounts:
    total: int
    trainable: int
    root: int  # outside every block: the root FSDP unit, gathered for the whole step
    largest_unit: int  # the largest vision or LLaMA block


def parameter_counts(model: GladModel) -> ParameterCounts:
    """``model``'s parameters, and how FSDP's units (``sharded_units``, then the root) hold them."""
    units = sharded_units(model)
    in_units = {id(p) for unit in units for p in unit.parameters()}
    params = list(model.parameters())
    return ParameterCounts(total=sum(p.numel() for p in params),
                           trainable=sum(p.numel() for p in params if p.requires_grad),
                           root=sum(p.numel() for p in params if id(p) not in in_units),
                           largest_unit=max(sum(p.numel() for p in unit.parameters()) for unit in units))


@dataclass(frozen=True)
class FsdpMemory:
    """Bytes per process of a training step under FSDP with fp32 master weights."""

    sharded: int  # fp32 parameters, their fp32 gradients and AdamW's two fp32 moments, 1/shards of each
    gathered: int  # at most: the root unit and two blocks (running, prefetched) in the compute dtype, with their
    # unsharded gradients in the compute dtype and in fp32 for the reduction
    activations: int

    @property
    def total(self) -> int:
        return self.sharded + self.gathered + self.activations


def fsdp_memory(counts: ParameterCounts, shards: int, activations: int, compute_bytes: int = 2) -> FsdpMemory:
    """The step's memory per process with ``shards`` processes sharing each tensor (FSDP's ``shards`` = world size;
    HSDP's, the shard group); ``compute_bytes``: 2 for bf16 parameters, 4 for fp32."""
    per_trainable = FP32 + FP32 * ADAMW_MOMENTS  # its gradient and AdamW's moments
    sharded = (FP32 * counts.total + per_trainable * counts.trainable) // shards
    gathered = ((counts.root + 2 * counts.largest_unit) * compute_bytes
                + (counts.root + counts.largest_unit) * (compute_bytes + FP32))
    return FsdpMemory(sharded=sharded, gathered=gathered, activations=activations)
