"""The picklable spec every geometry teacher (VGGT, Pi3) is (``PooledPatchSpec``: the pooled last-frame target of
featcache.teachers.common.settings from a kind's trunk), and the record of such a kind (``pooled_kind``). Torch-free:
options are checked and teachers resolved before torch is imported."""

from __future__ import annotations

from abc import ABC, abstractmethod
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from featcache.errors import TeacherError, listed
from featcache.teachers.base import TeacherKind, TeacherSettings, pinned_provenance
from featcache.teachers.common.checkpoints import HUB_CHECKPOINT_FILE
from featcache.teachers.common.frames import check_grid, frame_windows
from featcache.teachers.common.settings import PRECISIONS, TargetSpec, check_layer, default_precision

if TYPE_CHECKING:  # built only where a teacher is
    from featcache.teachers.common.pooled import PooledPatchTeacher

__all__ = ["PooledPatchSpec", "pooled_kind"]

@dataclass(frozen=True)
class PooledPatchSpec(ABC):
    """A geometry teacher pinned by its settings and weights. A kind of it says what it fills (``array``), how it
    sees a frame (``preprocessing``, ``patch_grid``) and which trunk it runs (``trunk``); the rest is the same for
    every kind. ``config``: the kind's config (``depth``, ``patch_size``, ``feature_dim``, ``to_dict``)."""

    name: str
    config: Any
    target: TargetSpec
    weights: str | None = None  # the checkpoint file (a hub id's: its cached copy); None with random_init_seed
    weights_sha256: str | None = None
    random_init_seed: int | None = None
    # Arithmetic of the forward pass (PRECISIONS); None: by device (default_precision). Part of a store's identity:
    # rows of two precisions differ by up to ~0.5 % (docs/teacher.md).
    precision: str | None = None
    compile: bool = False  # torch.compile each block: the same values, faster after the first batch
    # Where frames are resized ("cpu": Pillow; "device": featcache.resample on the teacher's device). The same values
    # either way, so not part of a store's identity.
    preprocess: str = "cpu"

    array: ClassVar[str]
    config_kind: ClassVar[type]
    preprocessing: ClassVar[str]  # its id, recorded in a store's provenance (featcache.crop knows its region)

    @abstractmethod
    def patch_grid(self, frame_hw: tuple[int, int]) -> tuple[int, int]:
        """(rows, cols) of patches the trunk sees in a ``frame_hw`` (height, width) frame."""

    @abstractmethod
    def trunk(self) -> tuple[Any, Any, Any, Any]:
        """(random init, checkpoint loader, frame resize, the same resize on torch tensors on any device) of this
        kind's trunk, imported by the call: torch only where a teacher is built."""

    @classmethod
    def from_options(cls, name: str, config: Any, options: TeacherSettings) -> PooledPatchSpec:
        """The spec of ``options`` (its weights not pinned yet), its settings checked."""
        if options.precision is not None and options.precision not in PRECISIONS:
            raise TeacherError(f"--precision must be one of {listed(PRECISIONS)}, got {options.precision!r}")
        target = TargetSpec(layer=options.layer, grid=tuple(options.grid), window=options.window)
        check_layer(options.layer, config.depth, "--layer")
        return cls(name, config, target, precision=options.precision, compile=options.compile,
                   preprocess=options.preprocess)

    @property
    def row_shape(self) -> tuple[int, int]:
        return self.num_patches, self.feature_dim

    @property
    def num_patches(self) -> int:
        return self.target.num_patches

    @property
    def feature_dim(self) -> int:
        return self.config.feature_dim

    def check_frames(self, frame_shapes: dict[str, tuple[int, int]]) -> None:
        """Refuse a --grid larger than a camera's patch grid before any work: pooling would repeat tokens."""
        for shape in frame_shapes.values():
            check_grid(self.target.grid, self.patch_grid(shape))

    def decode(self, source, camera: str, start: int, stop: int) -> np.ndarray:
        return frame_windows(source, camera, start, stop, self.target.window)

    def join(self, parts: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(parts)

    def build(self, device: str = "cpu") -> PooledPatchTeacher:
        """The teacher this spec names, its weights checked to be the ones pinned."""
        from featcache.teachers.common.frozen import frozen_pinned
        from featcache.teachers.common.pooled import PooledPatchTeacher

        random_trunk, load_trunk, resize_frames, resize_on_device = self.trunk()
        trunk = frozen_pinned(self, random_trunk, load_trunk)
        if self.preprocess == "device" and resize_on_device is None:
            raise TeacherError(f"--preprocess device: teacher {self.name} has no resize on the device")
        resize = resize_on_device if self.preprocess == "device" else None
        return PooledPatchTeacher(trunk, self.target, device, resize_frames=resize_frames, resize_on_device=resize,
                                  precision=self.precision, compile=self.compile)  # fmt: skip

    def compute(
        self,
        teacher: PooledPatchTeacher,
        inputs: np.ndarray,
        batch_size: int,
        frames: np.ndarray,
        camera: str,
        device_lock: AbstractContextManager = nullcontext(),
    ) -> np.ndarray:
        from featcache.teachers.common.pooled import teacher_targets

        return teacher_targets(teacher, inputs, batch_size, frames, camera, device_lock)

    def for_device(self, device: str) -> PooledPatchSpec:
        """This spec with its precision decided for ``device``."""
        return self if self.precision else replace(self, precision=default_precision(device))

    @classmethod
    def from_provenance(cls, data: dict[str, Any]) -> PooledPatchSpec:
        """The spec a store's ``teacher`` provenance was made with, to recompute its rows."""
        return cls(
            name=data["name"],
            config=cls.config_kind.from_dict(data["config"]),
            target=TargetSpec(layer=data["layer"], grid=tuple(data["grid"]), window=data["window"]),
            weights=data["weights"],
            weights_sha256=data["weights_sha256"],
            random_init_seed=data["random_init_seed"],
            precision=data.get("precision"),
        )

    def provenance(self) -> dict[str, Any]:
        return pinned_provenance(self) | {
            "preprocessing": self.preprocessing,
            "layer": self.target.layer,
            "grid": list(self.target.grid),
            "window": self.target.window,
            "precision": self.precision,
        }


def pooled_kind(**fields: Any) -> TeacherKind:
    """The record of a kind of ``PooledPatchSpec``: what every such kind says alike (the options it takes, its
    checkpoint's file in a hub repository), then its own ``fields``."""
    return TeacherKind(**{
        "options": frozenset({"layer", "grid", "window", "compile", "precision", "preprocess"}),
        "fixed": {},
        "refusal": "{flags} applies to the latent action model (--teacher univla-lam), not {name}",
        "checkpoint_file": HUB_CHECKPOINT_FILE,
    } | fields)  # fmt: skip
