"""Pi3 (yyfz/Pi3) as a kind of teacher: the pooled target (featcache.teachers.common) from Pi3's trunk after Pi3's
preprocessing, into its own array. ``target.layer`` counts decoder block pairs (frame-wise, then global), as VGGT's
layers are counted. Torch-free."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from featcache.arrays import PI3_FEATURES
from featcache.crop import RESIZE_255000PX
from featcache.teachers.common.spec import PooledPatchSpec, pooled_kind
from featcache.teachers.pi3.config import CHECKPOINT_KEYS, PRESETS, Pi3Config

__all__ = ["PI3", "Pi3Spec"]


@dataclass(frozen=True)
class Pi3Spec(PooledPatchSpec):
    config: Pi3Config

    array: ClassVar[str] = PI3_FEATURES
    config_kind: ClassVar[type] = Pi3Config
    preprocessing: ClassVar[str] = RESIZE_255000PX.id

    def patch_grid(self, frame_hw: tuple[int, int]) -> tuple[int, int]:
        from featcache.teachers.pi3.preprocess import target_size

        height, width = target_size(*frame_hw)
        return height // self.config.patch_size, width // self.config.patch_size

    def trunk(self) -> tuple[Any, Any, Any, Any]:
        from featcache.teachers.pi3.preprocess import resize_frames, resize_frames_on_device
        from featcache.teachers.pi3.weights import load_pi3, random_pi3

        return random_pi3, load_pi3, resize_frames, resize_frames_on_device


PI3 = pooled_kind(
    name="Pi3",
    help="Pi3 ({presets}: pi3_features)",
    presets=PRESETS,
    custom="pi3-custom",
    spec=Pi3Spec,
    check_weights=CHECKPOINT_KEYS.check_file,
    weights_hint="PATH (or a hub id such as yyfz233/Pi3)",
)
