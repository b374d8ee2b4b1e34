"""Teacher presets and the picklable spec from which each worker builds its own teacher.

Two kinds of teacher fill a store, each its own array: VGGT (``TeacherSpec``: pooled features) and UniVLA's latent
action model (``LAMSpec``: four codes per frame). The runner sees one interface (``featcache.teachers.base.
TeacherRecipe``): the rows' shape and dtype, which frames a row needs (``decode``), and the rows of them
(``compute``).
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from featcache.arrays import FEATURES, PI3_FEATURES
from featcache.crop import PREPROCESSING
from featcache.errors import TeacherError
from featcache.options import TeacherOptions
from featcache.teachers.base import pinned_provenance
from featcache.teachers.checkpoints import checkpoint_path, pinned_sha256
from featcache.teachers.lam.config import HUB_CHECKPOINT_FILE as LAM_CHECKPOINT_FILE
from featcache.teachers.lam.config import PRESETS as LAM_PRESETS
from featcache.teachers.lam.config import LAMConfig
from featcache.teachers.lam.spec import CUSTOM as LAM_CUSTOM
from featcache.teachers.lam.spec import DEFAULT_WINDOW as LAM_WINDOW
from featcache.teachers.lam.spec import LAMSpec
from featcache.teachers.pi3.config import PRESETS as PI3_PRESETS
from featcache.teachers.pi3.config import Pi3Config
from featcache.teachers.vggt.config import PRECISIONS, PRESETS, TargetSpec, VGGTConfig
from featcache.teachers.vggt.fit import check_weights
from featcache.teachers.vggt.frames import check_grid, frame_windows, patch_grid

if TYPE_CHECKING:  # resolving a teacher imports no torch: only building one does
    from featcache.teachers.vggt.teacher import VGGTTeacher

__all__ = [
    "LAMSpec",
    "Pi3Spec",
    "TeacherSpec",
    "build_teacher",
    "load_teacher",
    "resolve_teacher",
    "spec_from_provenance",
]

CUSTOM = "vggt-custom"
PI3_CUSTOM = "pi3-custom"


@dataclass(frozen=True)
class TeacherSpec:
    name: str
    config: VGGTConfig
    target: TargetSpec
    weights: str | None = None  # the checkpoint file (a hub id's: its cached copy); None with random_init_seed
    weights_sha256: str | None = None
    random_init_seed: int | None = None
    # Arithmetic of the forward pass (PRECISIONS); None: by device, fp32 on the CPU, bf16-autocast on CUDA. Part of
    # a store's identity: rows of two precisions differ by up to ~0.5 % (docs/teacher.md).
    precision: str | None = None
    compile: bool = False  # torch.compile each block: the same values, faster after the first batch

    array: ClassVar[str] = FEATURES
    config_kind: ClassVar[type] = VGGTConfig

    @property
    def row_shape(self) -> tuple[int, int]:
        return self.num_patches, self.feature_dim

    def check_frames(self, frame_shapes: dict[str, tuple[int, int]]) -> None:
        """Refuse a --grid larger than a camera's patch grid before any work: pooling would repeat tokens."""
        for shape in frame_shapes.values():
            check_grid(self.target.grid, patch_grid(self.config, shape))

    def decode(self, source, camera: str, start: int, stop: int) -> np.ndarray:
        return frame_windows(source, camera, start, stop, self.target.window)

    def join(self, parts: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(parts)

    def build(self, device: str = "cpu") -> VGGTTeacher:
        return build_teacher(self, device)

    def trunk_kind(self) -> tuple[Any, Any, Any]:
        """(random init, checkpoint loader, teacher class) of this spec's trunk, imported here: torch only where a
        teacher is built."""
        from featcache.teachers.vggt.teacher import VGGTTeacher
        from featcache.teachers.vggt.weights import load_aggregator, random_aggregator

        return random_aggregator, load_aggregator, VGGTTeacher

    def compute(
        self,
        teacher: VGGTTeacher,
        inputs: np.ndarray,
        batch_size: int,
        frames: np.ndarray,
        camera: str,
        device_lock: AbstractContextManager = nullcontext(),
    ) -> np.ndarray:
        from featcache.teachers.vggt.teacher import teacher_targets

        return teacher_targets(teacher, inputs, batch_size, frames, camera, device_lock)

    def for_device(self, device: str) -> TeacherSpec:
        """This spec with its precision decided for ``device``."""
        return self if self.precision else replace(self, precision="bf16-autocast" if device.startswith("cuda") else "fp32")

    @property
    def num_patches(self) -> int:
        return self.target.num_patches

    @property
    def feature_dim(self) -> int:
        return self.config.feature_dim

    @classmethod
    def from_provenance(cls, data: dict[str, Any]) -> TeacherSpec:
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
            "preprocessing": PREPROCESSING,
            "layer": self.target.layer,
            "grid": list(self.target.grid),
            "window": self.target.window,
            "precision": self.precision,
        }


@dataclass(frozen=True)
class Pi3Spec(TeacherSpec):
    """Pi3's features (yyfz/Pi3): VGGT's target, from Pi3's trunk after Pi3's preprocessing, into their own array.
    ``target.layer`` counts decoder block pairs (frame-wise, then global), as VGGT's layers are counted."""

    config: Pi3Config

    array: ClassVar[str] = PI3_FEATURES
    config_kind: ClassVar[type] = Pi3Config

    def check_frames(self, frame_shapes: dict[str, tuple[int, int]]) -> None:
        from featcache.teachers.pi3.preprocess import target_size

        patch = self.config.patch_size
        for shape in frame_shapes.values():
            height, width = target_size(*shape)
            check_grid(self.target.grid, (height // patch, width // patch))

    def trunk_kind(self) -> tuple[Any, Any, Any]:
        from featcache.teachers.pi3.teacher import Pi3Teacher
        from featcache.teachers.pi3.weights import load_pi3, random_pi3

        return random_pi3, load_pi3, Pi3Teacher

    def provenance(self) -> dict[str, Any]:
        from featcache.teachers.pi3.preprocess import PREPROCESSING as PI3_PREPROCESSING

        return super().provenance() | {"preprocessing": PI3_PREPROCESSING}


def _is_pi3(name: str) -> bool:
    return name in PI3_PRESETS or name == PI3_CUSTOM


_VGGT_ONLY = {"layer": "--layer", "grid": "--grid", "window": "--window", "compile": "--compile"}


def resolve_teacher(teacher: str | TeacherOptions | None = None, **fields: Any) -> TeacherSpec | LAMSpec:
    """Check the options and pin the weights by checksum, once, before any work is planned.

    ``teacher``: a preset name or ``TeacherOptions``; ``fields``: ``TeacherOptions`` fields to set, the others keep
    their defaults (``resolve_teacher("vggt-tiny", random_init=True, grid=(4, 4))``).
    """
    if isinstance(teacher, TeacherOptions):
        options = replace(teacher, **fields)
    else:
        options = TeacherOptions(**({"name": teacher} if teacher is not None else {}), **fields)
    name = options.name
    if name in LAM_PRESETS or name == LAM_CUSTOM:
        defaults = TeacherOptions()
        given = [flag for field, flag in _VGGT_ONLY.items() if getattr(options, field) != getattr(defaults, field)]
        given += ["--precision"] if options.precision not in (None, "fp32") else []
        if given:
            raise TeacherError(
                f"{', '.join(given)} apply to VGGT teachers; the latent action model pairs frames by --lam-window "
                "and runs in fp32 (its codes are nearest-codebook choices)"
            )
        window = LAM_WINDOW if options.lam_window is None else options.lam_window
        return _resolve_lam(name, options.config, options.weights, options.random_init, options.seed, window)
    if options.lam_window is not None:
        raise TeacherError(f"--lam-window applies to the latent action model (--teacher univla-lam), not {name}")
    if options.precision is not None and options.precision not in PRECISIONS:
        raise TeacherError(f"--precision must be one of {', '.join(PRECISIONS)}, got {options.precision!r}")
    spec = _resolve(name, options.config, options.weights, options.random_init, options.seed, options.layer,
                    options.grid, options.window)  # fmt: skip
    return replace(spec, precision=options.precision, compile=options.compile)


def _resolve(name, config_path, weights, random_init, seed, layer, grid, window) -> TeacherSpec:
    kind, presets, custom, hub_id = (Pi3Spec, PI3_PRESETS, PI3_CUSTOM, "yyfz233/Pi3") if _is_pi3(name) else (
        TeacherSpec, PRESETS, CUSTOM, "facebook/VGGT-1B")  # fmt: skip
    if config_path is not None:
        config, name = kind.config_kind.from_json(config_path), custom
    elif name in presets:
        config = presets[name]
    else:
        known = ", ".join([*PRESETS, *PI3_PRESETS, *LAM_PRESETS])
        raise TeacherError(f"unknown teacher {name!r}; known: {known} (or --teacher-config JSON)")
    target = TargetSpec(layer=layer, grid=tuple(grid), window=window)
    if not -config.depth <= layer < config.depth:
        raise TeacherError(f"--layer {layer} out of range for a teacher of depth {config.depth}")
    if _random_weights(random_init, weights, f"PATH (or a hub id such as {hub_id})"):
        return kind(name, config, target, random_init_seed=seed)
    # The checkpoint is pinned by its file: a hub id's model.safetensors is downloaded here, once, into the hub cache.
    # Only its header is read (to refuse a checkpoint that does not fit) and its bytes hashed; the workers load that
    # same cached file, so they never ask the hub, and build_teacher checks they loaded what was hashed here.
    path = checkpoint_path(weights)
    if kind is Pi3Spec:
        from featcache.teachers.pi3.weights import check_pi3_weights

        check_pi3_weights(path, config)
    else:
        check_weights(path, config)
    return kind(name, config, target, weights=str(path), weights_sha256=pinned_sha256(path))


def _random_weights(random_init: bool, weights: str | None, what: str) -> bool:
    """True for --random-init; refuses both or neither of it and --teacher-weights (``what``: the weights asked for)."""
    if random_init and weights is not None:
        raise TeacherError("--random-init and --teacher-weights exclude each other")
    if not random_init and weights is None:
        raise TeacherError(f"give --teacher-weights {what}, or --random-init")
    return random_init


def _resolve_lam(name, config_path, weights, random_init, seed, window) -> LAMSpec:
    if config_path is not None:
        config, name = LAMConfig.from_json(config_path), LAM_CUSTOM
    elif name in LAM_PRESETS:
        config = LAM_PRESETS[name]
    else:
        raise TeacherError(f"--teacher {LAM_CUSTOM} needs --teacher-config JSON (LAM config fields)")
    if _random_weights(random_init, weights, "lam-stage-2.ckpt (a local file, or a hub id such as "
                       "qwbu/univla-latent-action-model)"):  # fmt: skip
        return LAMSpec(name, config, window, random_init_seed=seed)
    path = checkpoint_path(weights, LAM_CHECKPOINT_FILE)
    from featcache.teachers.lam.weights import check_lam_weights

    check_lam_weights(path, config)
    return LAMSpec(name, config, window, weights=str(path), weights_sha256=pinned_sha256(path))


def spec_from_provenance(data: dict[str, Any]) -> TeacherSpec | LAMSpec:
    """The spec an array's ``teacher`` provenance was made with, to recompute its rows."""
    if data["name"] in LAM_PRESETS or data["name"] == LAM_CUSTOM:
        return LAMSpec.from_provenance(data)
    return (Pi3Spec if _is_pi3(data["name"]) else TeacherSpec).from_provenance(data)


def build_teacher(spec: TeacherSpec, device: str = "cpu") -> VGGTTeacher:
    """The teacher ``spec`` names (VGGT's, or Pi3's: ``trunk_kind``), its weights checked to be the ones pinned."""
    random_trunk, load_trunk, teacher_kind = spec.trunk_kind()
    if spec.random_init_seed is not None:
        trunk = random_trunk(spec.config, seed=spec.random_init_seed)
    else:
        trunk = load_trunk(spec.weights, spec.config)
        if spec.weights_sha256 and trunk.weights_sha256 != spec.weights_sha256:
            raise TeacherError(f"teacher weights {spec.weights} changed since the run started (sha256 "
                               f"{trunk.weights_sha256}, expected {spec.weights_sha256})")  # fmt: skip
    return teacher_kind(trunk, spec.target, device=device, precision=spec.precision, compile=spec.compile)


@lru_cache(maxsize=2)
def load_teacher(spec: TeacherSpec | LAMSpec, device: str):
    """One teacher per process and device: workers load it on their first task, never receive it."""
    return spec.build(device)
