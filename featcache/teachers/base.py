"""What a kind of teacher is (``TeacherKind``, one record each: featcache.teachers.kinds registers them) and what the
runner needs of a teacher: its recipe (``TeacherRecipe``, picklable, sent with every task) and, for a geometry
teacher, the loaded model's two steps (``Teacher``)."""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from featcache.crop import PREPROCESSINGS, Preprocessing
from featcache.errors import NonFiniteTargetsError, TeacherError

if TYPE_CHECKING:  # recipes are resolved and checked without torch
    import torch

__all__ = [
    "OPTION_FLAGS",
    "Teacher",
    "TeacherKind",
    "TeacherRecipe",
    "TeacherSettings",
    "pinned_provenance",
    "read_config_json",
    "refuse_non_finite",
]

# The teacher options that only some kinds take (``TeacherKind.options``), with their flags; every kind takes the
# others (name, config, weights, random_init, seed).
OPTION_FLAGS = {"layer": "--layer", "grid": "--grid", "window": "--window", "compile": "--compile",
                "precision": "--precision", "preprocess": "--preprocess", "lam_window": "--lam-window"}  # fmt: skip


class TeacherSettings(Protocol):
    """What a kind's spec reads of the options it takes (``featcache.teachers.options.TeacherOptions``)."""

    layer: int
    grid: tuple[int, int]
    window: int
    precision: str | None
    compile: bool
    preprocess: str
    lam_window: int | None


@dataclass(frozen=True)
class TeacherKind:
    """A kind of teacher: everything the rest of featcache asks of one, so that adding a kind is one record and one
    ``register_teacher`` call.

    ``spec``: its ``TeacherRecipe`` class, with ``from_options(name, config, options)`` (the spec of
    ``TeacherOptions``, weights not pinned yet, its settings checked), ``from_provenance`` and the class attributes
    ``array`` (the store array it fills), ``config_kind`` (its config class: ``from_json``, ``from_dict``) and
    ``preprocessing`` (its id, as provenance records it).
    """

    name: str  # in messages: "{name} config fields"
    help: str  # in --teacher's help: what it is and fills, with its {presets}
    presets: Mapping[str, Any]  # preset name → config
    custom: str  # the name of a teacher made from a --teacher-config file
    spec: type
    check_weights: Callable[[Path, Any], None]  # refuses a checkpoint file that does not fit a config; torch-free
    checkpoint_file: str  # the file of a hub repository that holds the weights
    weights_hint: str  # what --teacher-weights takes, for "give --teacher-weights {weights_hint}, or --random-init"
    options: frozenset[str]  # the OPTION_FLAGS fields it takes
    fixed: Mapping[str, Any]  # of the others, the value it runs with, which may be asked for (the LAM's fp32)
    refusal: str  # why it takes no other: "{flags} …", with the teacher's {name}

    @property
    def array(self) -> str:
        return self.spec.array

    @property
    def config(self) -> type:
        return self.spec.config_kind

    @property
    def region(self) -> Preprocessing | None:
        """Its preprocessing as featcache.crop declares it (the part of a frame its rows describe, which the
        student is shown); ``None`` for rows that describe no image region (codes)."""
        return PREPROCESSINGS.get(self.spec.preprocessing)

    def owns(self, name: str) -> bool:
        return name in self.presets or name == self.custom


def read_config_json(path: str | Path) -> dict[str, Any]:
    """A teacher config file's object; one that wraps it as ``{"config": {...}}`` (the reference files) works too."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise TeacherError(f"teacher config not found: {path}") from None
    except json.JSONDecodeError as err:
        raise TeacherError(f"teacher config {path} is not valid JSON: {err}") from None
    if isinstance(data, dict) and isinstance(data.get("config"), dict):
        data = data["config"]
    if not isinstance(data, dict):
        raise TeacherError(f"teacher config {path} must hold a JSON object")
    return data


def pinned_provenance(spec: Any) -> dict[str, Any]:
    """What pins any teacher's rows: its name, config and weights (by sha256, or a random-init seed)."""
    return {
        "name": spec.name,
        "config": spec.config.to_dict(),
        "weights": spec.weights,
        "weights_sha256": spec.weights_sha256,
        "random_init_seed": spec.random_init_seed,
        "real_teacher": spec.random_init_seed is None,
    }


class TeacherRecipe(Protocol):
    """A teacher pinned by its settings and weights (a ``PooledPatchSpec``: VGGT's or Pi3's features; ``LAMSpec``:
    latent actions)."""

    array: str  # the store array it fills (a kind of featcache.arrays, which decides the rows' dtype)
    precision: str | None

    @property
    def row_shape(self) -> tuple[int, ...]: ...

    def for_device(self, device: str) -> TeacherRecipe:
        """This recipe with its device-dependent settings decided."""
        ...

    def provenance(self) -> dict[str, Any]: ...

    def check_frames(self, frame_shapes: dict[str, tuple[int, int]]) -> None:
        """Refuse, before any work, frames this teacher cannot make rows of."""
        ...

    def decode(self, source: Any, camera: str, start: int, stop: int) -> Any:
        """What rows ``[start, stop)`` (global frames) are computed from, decoded from ``source``."""
        ...

    def join(self, parts: list[Any]) -> Any:
        """``decode``'s outputs for several runs of frames, as one."""
        ...

    def build(self, device: str) -> Any:
        """The model, loaded on ``device``."""
        ...

    def compute(
        self, model: Any, inputs: Any, batch_size: int, frames: np.ndarray, camera: str, device_lock: AbstractContextManager
    ) -> np.ndarray:
        """Rows ``[N, *row_shape]`` of the array kind's dtype, checked valid; only device work runs under ``device_lock``."""
        ...


class Teacher(Protocol):
    @property
    def feature_dim(self) -> int: ...

    def prepare(self, windows: np.ndarray) -> torch.Tensor:
        """``[N, T, H, W, 3]`` uint8 RGB windows → the teacher's input, on the CPU: no device work."""
        ...

    def encode(self, prepared: torch.Tensor) -> torch.Tensor:
        """``prepare``'s output → ``[N, Np, D]`` float32 targets of each window's last frame (on the device)."""
        ...

    def targets(self, windows: np.ndarray) -> torch.Tensor:
        """``encode(prepare(windows))`` on the CPU."""
        ...

def refuse_non_finite(finite: list[np.ndarray], frames: np.ndarray, what: str) -> None:
    """Raise ``NonFiniteTargetsError`` naming the frames (``frames``: each row's global index) whose flag in the
    concatenated ``finite`` is False: a shard with any such row stores nothing."""
    bad = ~np.concatenate(finite)
    if bad.any():
        rows = np.asarray(frames)[bad].tolist()
        raise NonFiniteTargetsError(f"{what} at frames {rows[:8]}{' …' if len(rows) > 8 else ''}; nothing of it was stored")
