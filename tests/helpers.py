"""Small helpers shared by test modules."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def tiny_lam_config():
    """A small latent action model's configuration."""
    from featcache.teachers.lam import LAMConfig

    return LAMConfig(model_dim=32, latent_dim=8, enc_blocks=1, dec_blocks=1, num_heads=2, dino_depth=1)


def lerobot_frames(root: Path, camera: str, indices: list[int]) -> np.ndarray:
    """Frames decoded independently, through lerobot's own per-item access: ``[k, H, W, 3]`` uint8."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/sample", root=root, video_backend="pyav")
    images = [dataset[i][camera] for i in indices]
    return np.stack([(image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for image in images])


def stop_after(monkeypatch, shards: int, error: BaseException | None = None) -> None:
    """Make in-process runs fail (by default: stop, as if interrupted) from their ``shards + 1``-th task on; tasks run
    in threads, so they are counted atomically."""
    import itertools

    import featcache.runner.task as tasks

    real, started = tasks.run_unit, itertools.count()

    def run_unit(job, unit):
        if next(started) >= shards:
            raise error if error is not None else KeyboardInterrupt
        return real(job, unit)

    monkeypatch.setattr(tasks, "run_unit", run_unit)


def rename_task(root: Path, episode: int, task: str) -> None:
    """Give ``episode`` another task in the episodes metadata, as a user relabelling the data would."""
    path = next((root / "meta" / "episodes").glob("*/*.parquet"))
    table = pq.read_table(path)
    tasks = table.column("tasks").to_pylist()
    tasks[episode] = [task]
    column = table.schema.get_field_index("tasks")
    pq.write_table(table.set_column(column, table.schema.field(column), pa.array(tasks, table.schema.field(column).type)), path)


def insert_empty_episode(root: Path, position: int) -> None:
    """Make episode ``position`` of a LeRobot v3.0 dataset one without frames (the episodes from it on renumbered),
    as a recorder that saved an empty episode leaves it."""
    import json

    import pyarrow.compute as pc

    path = next((root / "meta" / "episodes").glob("*/*.parquet"))
    table = pq.read_table(path)
    rows = table.to_pylist()
    empty = dict(rows[min(position, len(rows) - 1)])
    before = rows[position - 1] if position > 0 else None
    empty |= {"length": 0, "tasks": empty["tasks"]}
    empty["dataset_from_index"] = empty["dataset_to_index"] = before["dataset_to_index"] if before else 0
    for key in empty:
        if key.endswith("_timestamp"):
            empty[key] = before[key.replace("from_", "to_")] if before else 0.0
    rows.insert(position, empty)
    for index, row in enumerate(rows):
        row["episode_index"] = index
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), path)
    for data in sorted((root / "data").rglob("*.parquet")):
        frames = pq.read_table(data)
        episodes = frames.column("episode_index")
        shifted = pc.if_else(pc.greater_equal(episodes, position), pc.add(episodes, 1), episodes)
        column = frames.schema.get_field_index("episode_index")
        pq.write_table(frames.set_column(column, frames.schema.field(column), shifted), data)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["total_episodes"] += 1
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))


@contextmanager
def lock_held_elsewhere(store: str | Path) -> Iterator[subprocess.Popen]:
    """Another live process holding the store's lock, killed on leaving."""
    holder = subprocess.Popen(
        [sys.executable, "-c", "import time; from featcache.store import StoreLock; "
         f"StoreLock({str(store)!r}).acquire(); print('held', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        yield holder
    finally:
        holder.kill()
        holder.wait()
