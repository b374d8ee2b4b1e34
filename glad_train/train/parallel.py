"""How the model is spread over the processes: ``--strategy ddp|fsdp|hsdp`` and ``--activation-checkpointing``.

* ddp: every process holds the whole model, its gradients and AdamW's state; gradients are all-reduced.
* fsdp: FSDP2 (``fully_shard``) on each vision block, each LLaMA block, then the whole model (the root unit: the
  embeddings, LM head, projector, towers' stems and the alignment MLP). Parameters, gradients and AdamW's state are
  sharded over all processes; a unit's parameters are gathered for its forward and backward only. With bf16
  (CUDA's default) parameters are gathered and computed in bf16 and gradients reduced in fp32 from fp32 masters.
* hsdp: the same, sharded within groups of ``--shard-size`` processes (default: a node) and replicated across the
  groups, a 2-D (replicate, shard) device mesh: the gathers stay on a node's fast links.

UniVLA's and OpenVLA's own training (FSDP1 ``HYBRID_SHARD`` with the same mixed precision) is the model here.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import nn
from torch.distributed.algorithms._checkpoint.checkpoint_wrapper import CheckpointImpl, checkpoint_wrapper
from torch.distributed.device_mesh import DeviceMesh, init_device_mesh
from torch.distributed.fsdp import FSDPModule, MixedPrecisionPolicy, fully_shard
from torch.distributed.tensor import DTensor
from torch.nn.parallel import DistributedDataParallel

from glad_train.config import Strategy
from glad_train.errors import ConfigError
from glad_train.model import GladModel
from glad_train.train.distributed import DistEnv

__all__ = ["Parallel", "sharded_units"]


def sharded_units(model: GladModel) -> list[nn.Module]:
    """The FSDP units below the root: every block of both vision towers, then every LLaMA block.

    The towers' last blocks never run (UniVLA reads the second-to-last); as units of their own they are never
    gathered, where inside the root unit they would be gathered with it at every step.
    """
    backbone = model.student.vision_backbone
    towers = (backbone.featurizer, backbone.fused_featurizer)
    return [*(block for tower in towers for block in tower.blocks), *model.student.language_model.model.layers]


@dataclass
class Parallel:
    """The strategy and its device mesh (``None`` for ddp)."""

    strategy: Strategy
    env: DistEnv
    mesh: DeviceMesh | None = None

    @classmethod
    def create(cls, strategy: Strategy, env: DistEnv, shard_size: int | None = None) -> Parallel:
        if strategy == "ddp":
            return cls(strategy, env)
        device = env.device.type
        if strategy == "fsdp":
            return cls(strategy, env, init_device_mesh(device, (env.world_size,), mesh_dim_names=("shard",)))
        shard = shard_size or env.local_world_size
        if env.world_size % shard:
            raise ConfigError(f"--strategy hsdp: {env.world_size} processes do not split into shard groups of "
                              f"{shard}; give a --shard-size that divides {env.world_size}")
        mesh = init_device_mesh(device, (env.world_size // shard, shard), mesh_dim_names=("replicate", "shard"))
        return cls(strategy, env, mesh)

    @property
    def sharded(self) -> bool:
        return self.mesh is not None

    def prepare(self, model: GladModel, bf16: bool, activation_checkpointing: bool) -> None:
        """In place, before the weights are loaded and the optimizer made: checkpoint wrappers, then FSDP units."""
        if activation_checkpointing:
            layers = model.student.language_model.model.layers
            for index, layer in enumerate(layers):
                # Non-reentrant: works with keyword arguments, with FSDP's hooks outside the recomputed region.
                layers[index] = checkpoint_wrapper(layer, checkpoint_impl=CheckpointImpl.NO_REENTRANT)
        if self.mesh is None:
            return
        policy = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32) if bf16 \
            else MixedPrecisionPolicy()
        for unit in sharded_units(model):
            fully_shard(unit, mesh=self.mesh, mp_policy=policy)
        fully_shard(model, mesh=self.mesh, mp_policy=policy)

    def wrap(self, model: nn.Module) -> nn.Module:
        """What the training step calls: DDP's wrapper around ``model`` with several ddp processes, else ``model``
        (FSDP's units are the model's own modules)."""
        if self.strategy != "ddp" or not self.env.distributed:
            return model
        device_ids = [self.env.device] if self.env.device.type == "cuda" else None
        return DistributedDataParallel(model, device_ids=device_ids)

    @contextlib.contextmanager
    def micro_batch(self, module: nn.Module, last: bool) -> Iterator[None]:
        """One micro-batch of an optimizer step; gradients are exchanged in full on the ``last`` one only.

        fsdp reduce-scatters every micro-batch's gradients, which keeps them sharded: the memory is worth more
        than the traffic. hsdp reduce-scatters within the shard group every time but all-reduces across groups
        on the last. ddp all-reduces on the last.
        """
        if isinstance(module, DistributedDataParallel) and not last:
            with module.no_sync():
                yield
            return
        if self.strategy == "hsdp" and isinstance(module, FSDPModule):
            module.set_requires_all_reduce(last)
        yield

    @staticmethod
    def clip_grad_norm(parameters: list[nn.Parameter], max_norm: float) -> float:
        """Clip the gradients' global norm to ``max_norm``; return the norm before clipping."""
        norm = torch.nn.utils.clip_grad_norm_(parameters, max_norm)
        # With FSDP the norm is a DTensor replicated over the mesh: every rank holds the whole value.
        return float(norm.full_tensor() if isinstance(norm, DTensor) else norm)
