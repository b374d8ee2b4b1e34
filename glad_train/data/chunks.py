"""Post-training's samples, as UniVLA's LIBERO post-training makes them (``RLDSBatchTransformLIBERO_withHis``), from
the dataset's action column and the store's latent actions.

For image frame ``t``: the action chunk ``a[t .. t + window - 1]``, normalised as UniVLA normalises LIBERO's
actions; the target codes, row ``t`` of the store's latent actions made with ``--lam-window window`` (the pair
``(t, t + window - 1)``); and, with probability ½, the previous step's codes, row ``t - 1``, as the prompt's history.
Only frames whose whole chunk lies in their episode are samples: UniVLA also trains on windows padded at the start
of an episode (its first frame repeated), which are left out here.

Actions: UniVLA's LIBERO transform first makes the gripper (dimension 6) 1 = open (``1 - clip(g, 0, 1)`` of LIBERO's
-1 open / +1 close), then normalises dimensions 0-5 to [-1, 1] between their 1st and 99th percentiles over the whole
dataset (``BOUNDS_Q99``: clipped; a dimension without spread is 0) and leaves the gripper as it is. The statistics are
saved as UniVLA's ``dataset_statistics.json``, which its evaluation un-normalises with.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from featcache import DatasetInfo, SourceSpec, open_source
from glad_train.data.actions import CODES_PER_FRAME, CodeSource
from glad_train.data.tokens import NUM_CODES
from glad_train.errors import ConfigError, DataMismatchError

__all__ = ["ACTION_DIM", "GRIPPER", "ActionStatistics", "PosttrainSamples", "chunk_frames", "read_actions", "univla_gripper"]

ACTION_DIM = 7  # LIBERO's end-effector deltas (6) and the gripper
GRIPPER = 6
_EPS = 1e-8


def read_actions(root: str | Path, column: str, num_frames: int) -> np.ndarray:
    """The ``column`` of every frame of the dataset at ``root`` (any layout its source reads), ``[num_frames, D]``
    by global index."""
    actions = open_source(SourceSpec(root=str(root))).column(column)
    if len(actions) != num_frames:
        raise DataMismatchError(f"the dataset at {root} holds {len(actions)} frames of {column!r}, not {num_frames}")
    if actions.shape[1] != ACTION_DIM:
        raise ConfigError(f"{column!r} of the dataset at {root} has {actions.shape[1]} dimensions; UniVLA's action "
                          f"decoder predicts LIBERO's {ACTION_DIM} (6 end-effector deltas and the gripper)")
    return actions


def univla_gripper(actions: np.ndarray) -> np.ndarray:
    """LIBERO's gripper (-1 open, +1 close) as UniVLA trains on it: 1 open, 0 closed."""
    out = np.array(actions, dtype=np.float64)
    out[:, GRIPPER] = 1.0 - np.clip(out[:, GRIPPER], 0.0, 1.0)
    return out


@dataclass(frozen=True)
class ActionStatistics:
    """UniVLA's action statistics (``rlds/utils/data_utils.py``): per dimension, and which are normalised."""

    mean: tuple[float, ...]
    std: tuple[float, ...]
    max: tuple[float, ...]
    min: tuple[float, ...]
    q01: tuple[float, ...]
    q99: tuple[float, ...]
    mask: tuple[bool, ...]
    num_transitions: int
    num_trajectories: int

    @classmethod
    def of(cls, actions: np.ndarray, num_trajectories: int) -> ActionStatistics:
        """Of the (gripper-transformed) actions of every frame."""
        def listed(values: np.ndarray) -> tuple[float, ...]:
            return tuple(float(v) for v in values)

        return cls(mean=listed(actions.mean(0)), std=listed(actions.std(0)), max=listed(actions.max(0)),
                   min=listed(actions.min(0)), q01=listed(np.quantile(actions, 0.01, axis=0)),
                   q99=listed(np.quantile(actions, 0.99, axis=0)),
                   mask=tuple(d != GRIPPER for d in range(actions.shape[1])), num_transitions=len(actions),
                   num_trajectories=num_trajectories)  # fmt: skip

    def normalise(self, actions: np.ndarray) -> np.ndarray:
        """UniVLA's ``normalize_action_and_proprio``: the masked dimensions between q01 and q99, clipped; then
        every dimension without spread (min == max) 0."""
        low, high, mask = np.asarray(self.q01), np.asarray(self.q99), np.asarray(self.mask)
        scaled = np.clip(2.0 * (actions - low) / (high - low + _EPS) - 1.0, -1.0, 1.0)
        out = np.where(mask, scaled, actions)
        return np.where(np.asarray(self.min) == np.asarray(self.max), 0.0, out)

    def to_univla(self, name: str) -> dict[str, Any]:
        """``dataset_statistics.json`` as UniVLA writes it (``save_dataset_statistics``), keyed by dataset name."""
        action = {k: list(getattr(self, k)) for k in ("mean", "std", "max", "min", "q01", "q99", "mask")}
        return {name: {"action": action, "num_transitions": self.num_transitions,
                       "num_trajectories": self.num_trajectories}}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ActionStatistics:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


def chunk_frames(info: DatasetInfo, episodes: Sequence[int], window: int) -> np.ndarray:
    """The frames of ``episodes`` whose chunk of ``window`` actions lies within their episode."""
    frames = [np.arange(info.episodes[e].start, info.episodes[e].stop - window + 1) for e in episodes]
    return np.concatenate(frames).astype(np.int64) if frames else np.zeros(0, dtype=np.int64)


@dataclass(frozen=True)
class PosttrainSamples:
    """What a post-training item carries besides pretraining's: the chunk, and the history codes (picklable, for
    DataLoader workers)."""

    actions: np.ndarray  # [num_frames, ACTION_DIM] float32, normalised
    episode_start: np.ndarray  # [num_frames] int64: the first frame of each frame's episode
    codes: CodeSource
    window: int
    seed: int

    def chunk(self, index: int) -> np.ndarray:
        return self.actions[index : index + self.window]

    def history(self, epoch: int, index: int) -> tuple[int, ...]:
        """The previous step's four codes, drawn with probability ½ per (seed, epoch, frame); none for an episode's
        first frame."""
        if index == self.episode_start[index] or np.random.default_rng([self.seed, epoch, index]).random() >= 0.5:
            return ()
        codes = np.asarray(self.codes.codes(index - 1, {})).reshape(-1)
        if codes.size != CODES_PER_FRAME or codes.min() < 0 or codes.max() >= NUM_CODES:
            raise ConfigError(f"frame {index - 1}: latent actions are {CODES_PER_FRAME} codes in 0..{NUM_CODES - 1}, "
                              f"got {codes.tolist()}")  # fmt: skip
        return tuple(int(c) for c in codes)
