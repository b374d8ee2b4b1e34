"""Items for the student: a frame, its prompt and action tokens as UniVLA lays them out, and its own frame's
cached target.

The dataset is a small picklable description; each process (the main one, every DataLoader worker) opens the
LeRobot dataset and the feature store itself on first use.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from featcache import FEATURES, FeatureStore, FrameSource, SourceSpec, open_source, open_store, to_rgb
from glad_train.data.actions import ActionTokens
from glad_train.data.augment import UniVLAAugment, crop_targets
from glad_train.data.chunks import PosttrainSamples
from glad_train.data.tokens import UniVLATokenizer, sample_ids
from glad_train.data.transforms import StudentView
from glad_train.errors import ConfigError, DataMismatchError

__all__ = ["PairedSpec", "GladDataset", "action_bounds"]

# Naming the decoder spares lerobot probing for torchcodec, which needs system FFmpeg libraries.
VIDEO_BACKEND = "pyav"


@dataclass(frozen=True)
class PairedSpec:
    """Where the frames and targets are, and how an item is made of them."""

    root: str
    cache: str
    camera: str
    view: StudentView
    verify_checksums: bool = True
    array: str = FEATURES  # the store array of the targets


def _local_repo_id(root: str) -> str:
    # As featcache names a local dataset: lerobot wants a repo id even for a folder.
    return f"local/{Path(root).name}"


class SourceRows:
    """A dataset's rows as lerobot's ``LeRobotDataset[i]`` gives them (the camera's frame ``[C, H, W]`` uint8, the
    data columns, ``task``), read through featcache's source: for the layouts lerobot 0.6.1 refuses (v2.x)."""

    def __init__(self, source: FrameSource, camera: str) -> None:
        self.source, self.camera = source, camera

    def __len__(self) -> int:
        return self.source.info.num_frames

    def __getitem__(self, index: int) -> dict[str, Any]:
        row = self.source.row(index, self.camera)
        row[self.camera] = torch.from_numpy(np.ascontiguousarray(row[self.camera])).permute(2, 0, 1)
        return row


def _open_lerobot(root: str, camera: str) -> Any:
    """The rows of the dataset at ``root``: lerobot's dataset of the folder, for its episodes with frames (lerobot
    counts an episode without rows as missing from the folder, and would go to the hub for it; its rows are then the
    dataset's own, in order); for a layout lerobot does not read (v2.x), the same rows through featcache's source."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    source = open_source(SourceSpec(root=root))
    if not source.lerobot_reads:  # an RLDS folder, a v2.x dataset
        return SourceRows(source, camera)
    episodes = [e.index for e in source.info.episodes if e.length > 0]
    try:
        return LeRobotDataset(_local_repo_id(root), root=root, episodes=episodes, video_backend=VIDEO_BACKEND,
                              return_uint8=True)  # fmt: skip
    except Exception as err:  # lerobot's errors for a folder it cannot read are many kinds; one line
        raise DataMismatchError(f"lerobot cannot read the dataset at {root}: {' '.join(str(err).split())}") from None


def action_bounds(root: str, column: str = "action") -> tuple[tuple[float, ...], tuple[float, ...]]:
    """OpenVLA's bin bounds: the 1st and 99th percentiles of each action dimension (min and max without them), from
    the dataset's statistics of ``column`` (``FrameSource.stats``)."""
    stats = open_source(SourceSpec(root=root)).stats(column)
    if not stats:
        raise ConfigError(f"the dataset at {root} has no statistics for {column!r}, needed for the action bins")
    low, high = (stats["q01"], stats["q99"]) if "q01" in stats and "q99" in stats else (stats["min"], stats["max"])
    return tuple(float(v) for v in np.ravel(low)), tuple(float(v) for v in np.ravel(high))


def _uint8_hwc(image: torch.Tensor) -> np.ndarray:
    """A frame as lerobot gives it (``[C, H, W]``, float in [0, 1] for PNG-in-parquet) as ``[H, W, 3]`` uint8 RGB,
    whatever its channels (gray, RGBA): the same rule featcache extracted it with."""
    if image.dtype != torch.uint8:
        image = (image.clamp(0, 1) * 255).round().to(torch.uint8)
    return to_rgb(image.permute(1, 2, 0).numpy())


class GladDataset(Dataset):
    """Item ``i``: frame ``frames[i]`` (a global frame index) of ``spec.camera`` with everything the objective needs.

    ``pixels`` [3, 224, 224] uint8; ``input_ids`` (``[BOS] + prompt + action tokens + [</s>]``) and ``labels``
    (``IGNORE_INDEX`` but on the action tokens and ``</s>``), int64; ``target`` [Np, D] float16 (the store's row of
    the same global frame index and camera); ``index`` and ``episode``. With ``with_targets=False`` items carry no
    ``target``: the training loop reads a batch's targets itself (``TargetReader``), by ``index``.

    With ``augment`` (UniVLA's training augmentation), items are addressed ``(epoch, i)`` (``EpochBatchSampler``'s
    ``with_epoch``; a bare ``i`` is epoch 0): the student's 224x224 image is augmented with the draw of
    ``(seed, epoch, global frame index)`` and the item carries ``box`` [4] float64, the region it shows (top, left,
    height, width in fractions). With ``eval_crop``, the image is its centre 90 % (``eval_crop_box``) and ``box`` that
    box. A ``target`` read here is cropped to ``box`` (``crop_targets`` over ``grid``); ``TargetReader``'s are cropped
    by the training loop, on its device.
    """

    def __init__(self, spec: PairedSpec, frames: np.ndarray, tokenizer: UniVLATokenizer, actions: ActionTokens,
                 with_targets: bool = True, augment: UniVLAAugment | None = None, eval_crop: bool = False,
                 grid: tuple[int, int] | None = None, posttrain: PosttrainSamples | None = None) -> None:
        if augment is not None and eval_crop:
            raise ValueError("an item is either augmented (training) or centre-cropped (validation), not both")
        if with_targets and (augment is not None or eval_crop) and grid is None:
            raise ValueError("cropping the targets read with the items needs the teacher grid")
        self.spec = spec
        self.with_targets = with_targets
        self.augment, self.eval_crop, self.grid = augment, eval_crop, grid
        self.frames = np.asarray(frames, dtype=np.int64)
        self.tokenizer = tokenizer
        self.actions = actions
        self.posttrain = posttrain
        self._lerobot: Any = None
        self._store: FeatureStore | None = None
        self._prompts: dict[str, list[int]] = {}

    def __len__(self) -> int:
        return len(self.frames)

    def __getstate__(self) -> dict[str, Any]:
        # Workers open their own handles: neither lerobot's dataset nor zarr's arrays are shipped.
        return self.__dict__ | {"_lerobot": None, "_store": None, "_prompts": {}}

    @property
    def lerobot(self) -> Any:
        if self._lerobot is None:
            self._lerobot = _open_lerobot(self.spec.root, self.spec.camera)
        return self._lerobot

    @property
    def store(self) -> FeatureStore:
        if self._store is None:
            self._store = open_store(self.spec.cache, verify_checksums=self.spec.verify_checksums, array=self.spec.array)
        return self._store

    def _prompt_ids(self, task: str, history: tuple[int, ...] = ()) -> list[int]:
        if history:
            return self.tokenizer.prompt_ids(task, history)
        if task not in self._prompts:
            self._prompts[task] = self.tokenizer.prompt_ids(task)
        return self._prompts[task]

    def __getitem__(self, i: int | tuple[int, int]) -> dict[str, Any]:
        epoch, i = i if isinstance(i, tuple) else (0, i)
        index = int(self.frames[i])
        row = self.lerobot[index]
        if int(row["index"]) != index:
            raise DataMismatchError(f"{self.spec.root}: row {index} of the dataset holds frame {int(row['index'])}")
        history = self.posttrain.history(epoch, index) if self.posttrain is not None else ()
        input_ids, labels = sample_ids(self._prompt_ids(str(row["task"]), history),
                                       self.actions.token_ids(index, row).tolist(), self.tokenizer.eos_id)
        item = {
            "pixels": self.spec.view(_uint8_hwc(row[self.spec.camera])),
            "input_ids": torch.tensor(input_ids, dtype=torch.int64),
            "labels": torch.tensor(labels, dtype=torch.int64),
            "index": index,
            "episode": int(row["episode_index"]),
        }
        if self.posttrain is not None:
            item["actions"] = torch.from_numpy(self.posttrain.chunk(index).astype(np.float32))
        box = None
        if self.augment is not None:
            item["pixels"], box = self.augment(item["pixels"], epoch, index)
        elif self.eval_crop:
            item["pixels"], box = UniVLAAugment(0).eval_view(item["pixels"])  # no draw: the seed is unused
        if box is not None:
            item["box"] = torch.tensor(box, dtype=torch.float64)
        if self.with_targets:
            target = torch.from_numpy(self.store.targets(self.spec.camera, [index])[0])
            if box is not None:
                assert self.grid is not None  # checked in __init__
                target = crop_targets(target, self.grid, box)
            item["target"] = target
        return item
