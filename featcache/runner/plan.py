"""Planning: which shards are left to compute, and what a task is given and returns. Pure: no I/O, no torch."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from featcache.store.layout import StoreLayout

if TYPE_CHECKING:
    from featcache.sources.base import SourceSpec
    from featcache.teachers.base import TeacherRecipe

__all__ = ["ExtractJob", "ShardReceipt", "ShardUnit", "plan_units"]


@dataclass(frozen=True)
class ShardUnit:
    """One task: one shard of one camera. ``kept`` rows at its start were written before the store grew."""

    camera: str
    shard: int
    start: int
    stop: int
    kept: int = 0
    array: str = field(kw_only=True)

    @property
    def key(self) -> str:
        """A deterministic dask key: the same work gets the same name across runs."""
        return f"featcache-{self.array}-{self.camera}-{self.shard:08d}"

    @property
    def first_new(self) -> int:
        return self.start + self.kept

    @property
    def frames(self) -> int:
        """Frames to compute."""
        return self.stop - self.first_new


def plan_units(layout: StoreLayout, written: Mapping[str, Mapping[int, tuple[int, int]]]) -> list[ShardUnit]:
    """Every shard of every camera not written whole, in store order.

    ``written[camera][shard]`` is the ``(start, stop)`` a shard's record covers; a shard recorded before the store
    grew keeps its rows and computes only the new ones.
    """
    units = []
    for camera in layout.cameras:
        recorded = written.get(camera, {})
        for shard in range(layout.num_shards):
            start, stop = layout.shard_range(shard)
            covered = recorded.get(shard)
            if covered == (start, stop):
                continue
            kept = covered[1] - start if covered and covered[0] == start and covered[1] < stop else 0
            units.append(ShardUnit(camera, shard, start, stop, kept, array=layout.array))
    return units


@dataclass(frozen=True)
class ExtractJob:
    """Everything a worker needs, small enough to send with every task."""

    source: SourceSpec
    dataset_fingerprint: str
    teacher: TeacherRecipe
    store: str  # where this run writes: the store, or the replacement being built beside it
    batch_size: int  # these four as ExtractOptions gives them (the defaults are there)
    device: str
    torch_threads: int | None
    on_error: str


@dataclass(frozen=True)
class ShardReceipt:
    camera: str
    shard: int
    frames: int
    seconds: float
    checksum: str
    quarantined: list[dict[str, Any]] = field(default_factory=list)
