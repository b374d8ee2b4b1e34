"""The sample's scripted episodes as plain arrays, for the writers of layouts lerobot 0.6 does not write itself
(LeRobot v2.x, RLDS): the same frames, states, actions and tasks as ``write_sample_dataset`` records."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from featcache.sample.render import background_frame, render_cameras
from featcache.sample.scenes import action_vector, episode_script, frame_progress, gripper_pose, state_vector

__all__ = ["SampleEpisode", "sample_episodes"]


@dataclass(frozen=True)
class SampleEpisode:
    index: int
    task: str
    frames: dict[str, np.ndarray]  # camera → [T, H, W, 3] uint8
    states: np.ndarray  # [T, 8] float32
    actions: np.ndarray  # [T, 7] float32

    @property
    def length(self) -> int:
        return len(self.actions)


def sample_episodes(lengths: Sequence[int], cameras: Sequence[str], image_size: tuple[int, int], seed: int,
                    first: int = 0) -> Iterator[SampleEpisode]:  # fmt: skip
    """One scripted episode per length, numbered from ``first``, each a pure function of ``(seed, episode index)``."""
    background = background_frame(image_size)
    for index, length in enumerate(lengths, start=first):
        script = episode_script(seed, index)
        frames: dict[str, list[np.ndarray]] = {camera: [] for camera in cameras}
        states, actions = [], []
        for frame in range(length):
            progress = frame_progress(frame, length)
            pose = gripper_pose(script, progress)
            for camera, image in render_cameras(script, progress, pose, cameras, background).items():
                frames[camera].append(image)
            states.append(state_vector(pose))
            actions.append(action_vector(pose, gripper_pose(script, frame_progress(frame + 1, length))))
        yield SampleEpisode(index, script.task, {c: np.stack(f) for c, f in frames.items()},
                            np.stack(states).astype(np.float32), np.stack(actions).astype(np.float32))  # fmt: skip
