"""One process or many under torchrun: NCCL on GPUs, gloo on CPUs; the collectives the loop needs."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from glad_train.errors import ConfigError

__all__ = ["DistEnv", "barrier", "close_distributed", "gather_lists", "init_distributed", "mean_across"]


@dataclass(frozen=True)
class DistEnv:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    local_world_size: int = 1  # processes on this node (torchrun's LOCAL_WORLD_SIZE)
    owns_group: bool = False  # this process initialised the process group (and so destroys it)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def _device(option: str, local_rank: int) -> torch.device:
    if option == "auto":
        option = "cuda" if torch.cuda.is_available() else "cpu"
    if option.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"--device {option}: no CUDA device is available")
        device = torch.device(f"cuda:{local_rank}") if option == "cuda" else torch.device(option)
        torch.cuda.set_device(device)
        return device
    return torch.device("cpu")


def init_distributed(device: str = "auto", group: bool = False) -> DistEnv:
    """The process group torchrun describes (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``…), or a single process.

    ``group``: a single process gets a process group of one too (FSDP shards over a device mesh, which needs one).
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local_rank = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    local_world_size = int(os.environ.get("LOCAL_WORLD_SIZE", str(world_size)))
    resolved = _device(device, local_rank)
    owns = False
    if not dist.is_initialized() and (world_size > 1 or group):
        backend = "nccl" if resolved.type == "cuda" else "gloo"
        if world_size > 1:
            dist.init_process_group(backend, rank=rank, world_size=world_size)
        else:  # no torchrun, so no rendezvous address: an in-memory store serves a group of one
            dist.init_process_group(backend, store=dist.HashStore(), rank=0, world_size=1)
        owns = True
    if dist.is_initialized():
        rank, world_size = dist.get_rank(), dist.get_world_size()
        local_world_size = min(local_world_size, world_size)
    return DistEnv(rank=rank, world_size=world_size, local_rank=local_rank, device=resolved,
                   local_world_size=local_world_size, owns_group=owns)


def mean_across(values: dict[str, float], env: DistEnv) -> dict[str, float]:
    """The mean of each value over all ranks (the values themselves in a single process)."""
    if not env.distributed:
        return values
    keys = sorted(values)
    tensor = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=env.device)
    dist.all_reduce(tensor)
    return {k: float(v) / env.world_size for k, v in zip(keys, tensor.tolist(), strict=True)}


def gather_lists(items: list[str], env: DistEnv) -> list[str]:
    """Every rank's ``items``, concatenated in rank order, on every rank."""
    if not env.distributed:
        return items
    gathered: list[list[str] | None] = [None] * env.world_size
    dist.all_gather_object(gathered, items)
    return [item for part in gathered for item in part or []]


def barrier(env: DistEnv) -> None:
    if env.distributed:
        dist.barrier()


def close_distributed(env: DistEnv) -> None:
    if env.owns_group and dist.is_initialized():
        dist.destroy_process_group()
