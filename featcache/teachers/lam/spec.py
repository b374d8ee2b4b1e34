"""The latent action model as an offline teacher: which frames each row needs, and its codes for them.

Row t of the ``latent_actions`` array is the four codes of the pair (t, min(t + k, last frame of t's episode)),
k = window - 1, as UniVLA's ``chunk_act_obs`` pairs frames. A shard decodes its frames once, resized to 224x224, and
runs DINOv2 once per frame: frame t + k is the second frame of pair t and the first of pair t + k, and its patch
tokens serve both.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from featcache.arrays import LATENT_ACTIONS
from featcache.errors import TeacherError
from featcache.teachers.base import TeacherKind, TeacherSettings, pinned_provenance, refuse_non_finite
from featcache.teachers.lam.config import FRAME_SIZE, HUB_CHECKPOINT_FILE, NUM_CODES, PRESETS, LAMConfig

if TYPE_CHECKING:  # the spec is resolved and sent to workers without torch (or the sources); the model is built there
    from featcache.sources.base import FrameSource
    from featcache.teachers.lam.model import LatentActionModel

__all__ = ["CUSTOM", "DEFAULT_WINDOW", "LAM", "PREPROCESSING", "FramePairs", "LAMSpec", "frame_pairs"]

CUSTOM = "lam-custom"
DEFAULT_WINDOW = 10  # UniVLA pretrains with window 10; 3 for low-frequency datasets, 15 for high-frequency ones
PREPROCESSING = "resize-lanczos3-224-naive/to-tensor"  # Pillow LANCZOS to 224x224, aspect ignored; then /255


@dataclass(frozen=True)
class FramePairs:
    """``frames`` ``[M, 224, 224, 3]`` uint8, each decoded once; ``pairs`` ``[N, 2]``: row i's two frames."""

    frames: np.ndarray
    pairs: np.ndarray = field(repr=False)

    def __len__(self) -> int:
        return len(self.pairs)

    @staticmethod
    def join(parts: list[FramePairs]) -> FramePairs:
        offsets = np.cumsum([0] + [len(p.frames) for p in parts[:-1]])
        return FramePairs(
            np.concatenate([p.frames for p in parts]),
            np.concatenate([p.pairs + offset for p, offset in zip(parts, offsets, strict=True)]),
        )


def frame_pairs(source: FrameSource, camera: str, start: int, stop: int, window: int) -> FramePairs:
    """The pairs of global frames ``[start, stop)``: (t, min(t + window - 1, last frame of t's episode))."""
    from featcache.images import resize_lanczos
    from featcache.sources.base import segments

    step = window - 1
    parts = []
    for segment in segments(source.info.episodes, start, stop):
        last = segment.episode.length - 1
        until = min(segment.stop - 1 + step, last) + 1
        decoded = source.frames(camera, segment.episode, segment.first, until)
        frames = np.stack([resize_lanczos(frame, FRAME_SIZE) for frame in decoded])
        t = np.arange(segment.first, segment.stop)
        pairs = np.stack([t, np.minimum(t + step, last)], axis=1) - segment.first
        parts.append(FramePairs(frames, pairs))
    return FramePairs.join(parts)


@dataclass(frozen=True)
class LAMSpec:
    """UniVLA's latent action model, pinned (weights by sha256, or a random-init seed), and its pair window."""

    name: str
    config: LAMConfig
    window: int = DEFAULT_WINDOW
    weights: str | None = None
    weights_sha256: str | None = None
    random_init_seed: int | None = None

    array: ClassVar[str] = LATENT_ACTIONS
    config_kind: ClassVar[type] = LAMConfig
    preprocessing: ClassVar[str] = PREPROCESSING
    row_shape: ClassVar[tuple[int, ...]] = (NUM_CODES,)
    # The codes are nearest-codebook choices: arithmetic that moves the vectors can flip them, so the model runs in
    # float32 on every device.
    precision: ClassVar[str] = "fp32"

    def __post_init__(self) -> None:
        if self.window < 1:
            raise TeacherError(f"--lam-window must be >= 1 (pairs frame t with frame t + window - 1), got {self.window}")
        if self.config.num_latents > 255:
            raise TeacherError(f"a LAM of {self.config.num_latents} codes does not fit uint8 (255 marks rows unwritten)")

    @classmethod
    def from_options(cls, name: str, config: LAMConfig, options: TeacherSettings) -> LAMSpec:
        return cls(name, config, DEFAULT_WINDOW if options.lam_window is None else options.lam_window)

    def for_device(self, device: str) -> LAMSpec:
        return self

    def provenance(self) -> dict[str, Any]:
        return pinned_provenance(self) | {
            "preprocessing": self.preprocessing,
            "window": self.window,
            "precision": self.precision,
        }

    @classmethod
    def from_provenance(cls, data: dict[str, Any]) -> LAMSpec:
        return cls(
            name=data["name"],
            config=cls.config_kind.from_dict(data["config"]),
            window=data["window"],
            weights=data["weights"],
            weights_sha256=data["weights_sha256"],
            random_init_seed=data["random_init_seed"],
        )

    def check_frames(self, frame_shapes: dict[str, tuple[int, int]]) -> None:
        """Any frame size will do: every frame is resized to 224x224."""

    def decode(self, source: FrameSource, camera: str, start: int, stop: int) -> FramePairs:
        return frame_pairs(source, camera, start, stop, self.window)

    def join(self, parts: list[FramePairs]) -> FramePairs:
        return FramePairs.join(parts)

    def build(self, device: str = "cpu") -> LatentActionModel:
        from featcache.teachers.common.frozen import frozen_pinned
        from featcache.teachers.lam.model import random_lam
        from featcache.teachers.lam.weights import load_lam

        return frozen_pinned(self, random_lam, load_lam).to(device)

    def compute(
        self,
        model: LatentActionModel,
        inputs: FramePairs,
        batch_size: int,
        frames: np.ndarray,
        camera: str,
        device_lock: AbstractContextManager = nullcontext(),
    ) -> np.ndarray:
        """Codes ``[N, 4]`` uint8 of ``inputs``' pairs: DINOv2 over each frame once, then the encoder over the pairs,
        ``batch_size`` at a time. ``frames``: the global frame index of each row, for the error naming bad ones."""
        import torch

        device = next(model.parameters()).device
        codes, finite = [], []
        with torch.inference_mode():
            patches = []
            for i in range(0, len(inputs.frames), batch_size):
                pixels = torch.from_numpy(inputs.frames[i : i + batch_size]).permute(0, 3, 1, 2)
                with device_lock:
                    unit = pixels.to(device, non_blocking=True).float().div_(255)  # torchvision's ToTensor
                    patches.append(model.frame_patches(unit))
            patches = torch.cat(patches)
            pairs = torch.from_numpy(inputs.pairs).to(device)
            for j in range(0, len(pairs), batch_size):
                with device_lock:
                    emb, indices = model.encode_pairs(patches[pairs[j : j + batch_size]])
                finite.append(torch.isfinite(emb).flatten(1).all(1).cpu().numpy())
                codes.append(indices.to(torch.uint8).cpu().numpy())
        refuse_non_finite(finite, frames, f"latent action model output for camera {camera} is not finite")
        return np.concatenate(codes)


def _check_weights(path: Path, config: LAMConfig) -> None:
    from featcache.teachers.lam.weights import check_lam_weights  # torch: the checkpoint is a pickle

    check_lam_weights(path, config)


LAM = TeacherKind(
    name="LAM",
    help="UniVLA's latent action model ({presets}: four codes per frame)",
    presets=PRESETS,
    custom=CUSTOM,
    spec=LAMSpec,
    check_weights=_check_weights,
    checkpoint_file=HUB_CHECKPOINT_FILE,
    weights_hint="lam-stage-2.ckpt (a local file, or a hub id such as qwbu/univla-latent-action-model)",
    options=frozenset({"lam_window"}),
    fixed={"precision": LAMSpec.precision},
    refusal="{flags} apply to VGGT teachers; the latent action model pairs frames by --lam-window and runs in fp32 "
    "(its codes are nearest-codebook choices)",
)
