"""Teacher presets and the picklable spec from which each worker builds its own teacher."""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import torch

from featcache.errors import TeacherError
from featcache.teachers.vggt import (
    PRECISIONS,
    PREPROCESSING,
    PRESETS,
    TargetSpec,
    VGGTConfig,
    VGGTTeacher,
    check_weights,
    file_sha256,
    load_aggregator,
    random_aggregator,
)
from featcache.teachers.vggt.weights import checkpoint_path

__all__ = ["TeacherSpec", "resolve_teacher", "build_teacher", "load_teacher"]

CUSTOM = "vggt-custom"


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
            config=VGGTConfig.from_dict(data["config"]),
            target=TargetSpec(layer=data["layer"], grid=tuple(data["grid"]), window=data["window"]),
            weights=data["weights"],
            weights_sha256=data["weights_sha256"],
            random_init_seed=data["random_init_seed"],
            precision=data.get("precision"),
        )

    def provenance(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "config": self.config.to_dict(),
            "weights": self.weights,
            "weights_sha256": self.weights_sha256,
            "random_init_seed": self.random_init_seed,
            "real_teacher": self.random_init_seed is None,
            "preprocessing": PREPROCESSING,
            "layer": self.target.layer,
            "grid": list(self.target.grid),
            "window": self.target.window,
            "precision": self.precision,
        }


def resolve_teacher(
    name: str | None = "vggt-1b",
    config_path: str | Path | None = None,
    weights: str | None = None,
    random_init: bool = False,
    seed: int = 0,
    layer: int = -1,
    grid: tuple[int, int] = (16, 16),
    window: int = 1,
    precision: str | None = None,
    compile: bool = False,
) -> TeacherSpec:
    """Check the options and pin the weights by checksum, once, before any work is planned."""
    if precision is not None and precision not in PRECISIONS:
        raise TeacherError(f"--precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return replace(_resolve(name, config_path, weights, random_init, seed, layer, grid, window), precision=precision,
                   compile=compile)  # fmt: skip


def _resolve(name, config_path, weights, random_init, seed, layer, grid, window) -> TeacherSpec:
    if config_path is not None:
        config, name = VGGTConfig.from_json(config_path), CUSTOM
    elif name in PRESETS:
        config = PRESETS[name]
    else:
        raise TeacherError(f"unknown teacher {name!r}; known: {', '.join(PRESETS)} (or --teacher-config JSON)")
    target = TargetSpec(layer=layer, grid=tuple(grid), window=window)
    if not -config.depth <= layer < config.depth:
        raise TeacherError(f"--layer {layer} out of range for a teacher of depth {config.depth}")
    if random_init:
        if weights is not None:
            raise TeacherError("--random-init and --teacher-weights exclude each other")
        return TeacherSpec(name, config, target, random_init_seed=seed)
    if weights is None:
        raise TeacherError("give --teacher-weights PATH (or a hub id such as facebook/VGGT-1B), or --random-init")
    # The checkpoint is pinned by its file: a hub id's model.safetensors is downloaded here, once, into the hub cache.
    # Only its header is read (to refuse a checkpoint that does not fit) and its bytes hashed; the workers load that
    # same cached file, so they never ask the hub, and build_teacher checks they loaded what was hashed here.
    path = checkpoint_path(weights)
    check_weights(path, config)
    return TeacherSpec(name, config, target, weights=str(path), weights_sha256=file_sha256(path))


def build_teacher(spec: TeacherSpec, device: str | torch.device = "cpu") -> VGGTTeacher:
    if spec.random_init_seed is not None:
        aggregator = random_aggregator(spec.config, seed=spec.random_init_seed)
    else:
        aggregator = load_aggregator(spec.weights, spec.config)
        if spec.weights_sha256 and aggregator.weights_sha256 != spec.weights_sha256:
            raise TeacherError(
                f"teacher weights {spec.weights} changed since the run started "
                f"(sha256 {aggregator.weights_sha256}, expected {spec.weights_sha256})"
            )
    return VGGTTeacher(aggregator, spec.target, device=device, precision=spec.precision, compile=spec.compile)


@lru_cache(maxsize=2)
def load_teacher(spec: TeacherSpec, device: str) -> VGGTTeacher:
    """One teacher per process and device: workers load it on their first task, never receive it."""
    return build_teacher(spec, device)
