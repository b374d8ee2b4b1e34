"""UniVLA's evaluation-time action path after the decoder network: temporal ensembling of the overlapping chunks,
unnormalisation with the dataset's statistics, and the gripper as LIBERO's environment takes it."""

from __future__ import annotations

import numpy as np

__all__ = ["ENSEMBLE_DECAY", "ActionEnsemble", "env_gripper"]

ENSEMBLE_DECAY = 0.1  # weight exp(-0.1·k) for the chunk predicted k steps ago, as UniVLA's ActionDecoder weighs them


def env_gripper(action: np.ndarray) -> np.ndarray:
    """The gripper of an unnormalised action as LIBERO's env takes it: ``2g − 1``, binarised to its sign, then
    negated (UniVLA's ``normalize_gripper_action(binarize=True)`` and ``invert_gripper_action``)."""
    action = np.array(action, dtype=np.float64)
    action[..., -1] = -np.sign(2 * action[..., -1] - 1)
    return action


class ActionEnsemble:
    """One episode's ensembling state. ``add(chunk)`` takes the decoder's ``[window, D]`` chunk in [-1, 1] for this
    step (chunk[k] is its action for k steps ahead) and returns the env's action: the actions the last ``window``
    chunks hold for this step, weighted exp(-0.1·age) (age 0 for the newest), the ``mask``ed dimensions mapped from
    [-1, 1] to [q01, q99], then the gripper by ``env_gripper``. ``ensembled`` is that action before the gripper."""

    def __init__(self, window: int = 12, *, q01: np.ndarray, q99: np.ndarray, mask: np.ndarray) -> None:
        self.window = window
        self.q01, self.q99 = np.asarray(q01, dtype=np.float64), np.asarray(q99, dtype=np.float64)
        self.mask = np.asarray(mask, dtype=bool)
        if not self.q01.shape == self.q99.shape == self.mask.shape or self.q01.ndim != 1:
            raise ValueError(f"q01, q99 and mask must be [D] alike, got {self.q01.shape}, {self.q99.shape}, "
                             f"{self.mask.shape}")  # fmt: skip
        self.weights = np.exp(-ENSEMBLE_DECAY * np.arange(window))
        self.reset()

    def reset(self) -> None:
        self._chunks: list[np.ndarray] = []  # newest first
        self.ensembled: np.ndarray | None = None

    def add(self, chunk: np.ndarray) -> np.ndarray:
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.shape != (self.window, len(self.mask)):
            raise ValueError(f"expected a [{self.window}, {len(self.mask)}] chunk, got {list(chunk.shape)}")
        self._chunks = [chunk, *self._chunks[: self.window - 1]]
        # The chunk predicted `age` steps ago holds this step's action at row `age`.
        now = np.stack([c[age] for age, c in enumerate(self._chunks)])
        weights = self.weights[: len(now), None]
        action = (now * weights).sum(axis=0) / weights.sum()
        self.ensembled = np.where(self.mask, 0.5 * (action + 1) * (self.q99 - self.q01) + self.q01, action)
        return env_gripper(self.ensembled)
