"""One rank of the 2-process tests (spawned, so it lives in an importable module): the same runs under ddp, fsdp
and hsdp in one process group, each rank saving what the tests compare."""

from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.distributed as dist

# The runs, all with 2 processes x 1 sample per micro-batch: the global micro-batch of the 1-process reference
# (test_distributed.REFERENCE), so that both see the same samples at every step.
COMMON = dict(steps=6, batch_size=1, grad_accum=2, val_episodes=2, warmup_steps=2, device="cpu")
EARLY = dict(steps=2, fusion="early")


def run_rank(rank: int, world_size: int, port: int, store: str, base: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world_size),
                      LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world_size))
    torch.set_num_threads(1)
    import glad_train.train.checkpoint as checkpoints
    from glad_train import pretrain
    from glad_train.train import PRETRAIN, Trainer
    from tests.train.conftest import tiny_config

    hashed: list[str] = []  # the checkpoint files this rank checksums when it saves
    real_hashed = checkpoints._hashed

    def noting(folder, paths):
        hashed.extend(Path(p).name for p in paths)
        return real_hashed(folder, paths)

    checkpoints._hashed = noting

    # One group for all runs: a recipe that finds it initialised leaves it to us.
    dist.init_process_group("gloo", rank=rank, world_size=world_size)
    out, results = Path(base), Path(base) / "results"
    results.mkdir(exist_ok=True)
    try:
        # ddp: 3 steps, then validation over 11 frames: rank 1's share (5) runs out a batch before rank 0's (6).
        recipe = Trainer(tiny_config(store, out / "ddp", stop_after=3, **COMMON), PRETRAIN)
        try:
            recipe.setup()
            result = recipe.train()
        finally:
            recipe.cleanup()
        torch.save({"model": recipe.model.state_dict(), "history": result.history, "validation": result.validation},
                   results / f"ddp-rank{rank}.pt")
        # fsdp: 3 steps, then resumed for 3 more; hsdp (2 replicas of 1 shard) with activation checkpointing resumes
        # the same step-3 checkpoint.
        runs = {
            "fsdp-first": pretrain(tiny_config(store, out / "fsdp", strategy="fsdp", stop_after=3, **COMMON)),
            "fsdp-resumed": pretrain(tiny_config(store, out / "fsdp", strategy="fsdp", resume="latest", **COMMON)),
            "hsdp-resumed": pretrain(tiny_config(store, out / "hsdp", strategy="hsdp", shard_size=1,
                                                 activation_checkpointing=True,
                                                 resume=str(out / "fsdp" / "checkpoints" / "step_00000003"),
                                                 keep_checkpoints=1, **COMMON)),
            # Early fusion, sharded: its head and learned weight in the root unit.
            "fsdp-early": pretrain(tiny_config(store, out / "fsdp-early", **(COMMON | EARLY | {"strategy": "fsdp"}))),
        }
        torch.save({name: {"history": r.history, "validation": r.validation, "checkpoint": r.checkpoint}
                    for name, r in runs.items()} | {"hashed": hashed}, results / f"sharded-rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def run_posttrain_rank(rank: int, world_size: int, port: int, store: str, base: str, overrides: dict) -> None:
    """Post-training under fsdp, 2 processes x 1 sample: the losses of each step, saved by rank 0."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world_size),
                      LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world_size))
    torch.set_num_threads(1)
    from glad_train import PosttrainConfig, posttrain

    result = posttrain(PosttrainConfig(cache=store, out=str(Path(base) / "fsdp"), strategy="fsdp", batch_size=1,
                                       **overrides))  # fmt: skip
    if rank == 0:
        torch.save({"history": result.history, "checkpoint": result.checkpoint}, Path(base) / "posttrain-fsdp.pt")
