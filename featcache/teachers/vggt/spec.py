"""VGGT as a kind of teacher: the pooled target (featcache.teachers.common) from VGGT's aggregator after VGGT's crop
mode, into the ``features`` array. Torch-free."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from featcache.arrays import FEATURES
from featcache.crop import CROP_518
from featcache.teachers.common.spec import PooledPatchSpec, pooled_kind
from featcache.teachers.vggt.config import CHECKPOINT_KEYS, PRESETS, VGGTConfig, patch_grid

__all__ = ["VGGT", "VGGTSpec"]


@dataclass(frozen=True)
class VGGTSpec(PooledPatchSpec):
    """VGGT's features (facebook/VGGT-1B)."""

    config: VGGTConfig

    array: ClassVar[str] = FEATURES
    config_kind: ClassVar[type] = VGGTConfig
    preprocessing: ClassVar[str] = CROP_518.id

    def patch_grid(self, frame_hw: tuple[int, int]) -> tuple[int, int]:
        return patch_grid(self.config, frame_hw)

    def trunk(self) -> tuple[Any, Any, Any, Any]:
        from featcache.teachers.vggt.preprocess import resize_frames, resize_frames_on_device
        from featcache.teachers.vggt.weights import load_aggregator, random_aggregator

        return random_aggregator, load_aggregator, resize_frames, resize_frames_on_device


VGGT = pooled_kind(
    name="VGGT",
    help="a VGGT ({presets}: features)",
    presets=PRESETS,
    custom="vggt-custom",
    spec=VGGTSpec,
    check_weights=CHECKPOINT_KEYS.check_file,
    weights_hint="PATH (or a hub id such as facebook/VGGT-1B)",
)
