"""Small helpers shared by test modules."""

from __future__ import annotations

from pathlib import Path

import numpy as np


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
