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
import functools
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from timm.models.vision_transformer import Block as VisionBlock
from torch import nn
from torch.distributed.algorithms._checkpoint.checkpoint_wrapper import (
    CheckpointImpl,
    CheckpointWrapper,
    apply_activation_checkpointing,
    checkpoint_wrapper,
)
from torch.distributed.device_mesh import DeviceMesh, init_device_mesh
from torch.distributed.fsdp import FSDPModule, MixedPrecisionPolicy, fully_shard
from torch.distributed.tensor import DTensor
from torch.nn.parallel import DistributedDataParallel
from transformers.models.llama.modeling_llama import LlamaDecoderLayer

from glad_train.config.base import Strategy
from glad_train.errors import ConfigError
from glad_train.model import ActionDecoder, GladModel
from glad_train.train.distributed import DistEnv

__all__ = ["CHECKPOINTED_TYPES", "UNIT_TYPES", "Parallel", "sharded_units"]


# The modules that are FSDP units of their own, found by type wherever they sit: a wrapper (peft's LoRA, a
# checkpoint wrapper) moves them to other paths, never changes what they are.
UNIT_TYPES: tuple[type[nn.Module], ...] = (VisionBlock, LlamaDecoderLayer)
# Units whose parameters stay float32 under a bf16 policy: UniVLA's action decoder runs in fp32, outside autocast.
FP32_UNIT_TYPES: tuple[type[nn.Module], ...] = (ActionDecoder,)
CHECKPOINTED_TYPES: tuple[type[nn.Module], ...] = (LlamaDecoderLayer,)


def sharded_units(model: nn.Module) -> list[nn.Module]:
    """The FSDP units below the root, in the model's order: every block of both vision towers, then every LLaMA
    block (each inside its checkpoint wrapper, where it has one).

    The towers' last blocks never run (UniVLA reads the second-to-last); as units of their own they are never
    gathered, where inside the root unit they would be gathered with it at every step.
    """
    units, wrapped = [], set()
    for module in model.modules():
        if id(module) in wrapped:
            continue
        if isinstance(module, CheckpointWrapper) and isinstance(module._checkpoint_wrapped_module, UNIT_TYPES):
            wrapped.add(id(module._checkpoint_wrapped_module))
            units.append(module)
        elif isinstance(module, UNIT_TYPES):
            units.append(module)
    return units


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
            # Non-reentrant: works with keyword arguments, with FSDP's hooks outside the recomputed region.
            apply_activation_checkpointing(
                model, checkpoint_wrapper_fn=functools.partial(checkpoint_wrapper, checkpoint_impl=CheckpointImpl.NO_REENTRANT),
                check_fn=lambda module: isinstance(module, CHECKPOINTED_TYPES),
            )  # fmt: skip
        if self.mesh is None:
            return
        policy = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32) if bf16 \
            else MixedPrecisionPolicy()
        for unit in sharded_units(model):
            fully_shard(unit, mesh=self.mesh, mp_policy=policy)
        for unit in [m for m in model.modules() if isinstance(m, FP32_UNIT_TYPES)]:
            fully_shard(unit, mesh=self.mesh, mp_policy=MixedPrecisionPolicy(reduce_dtype=torch.float32))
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
