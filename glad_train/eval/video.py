"""Rollout videos as UniVLA saves them: the policy's 224² images at 30 fps, here as H.264 mp4 through PyAV."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["VIDEO_FPS", "write_video"]

VIDEO_FPS = 30


def write_video(path: Path, frames: Sequence[np.ndarray], fps: int = VIDEO_FPS) -> Path:
    """``frames`` (``[H, W, 3]`` uint8, even sides) into ``path``, written beside and renamed into place whole."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
    with av.open(str(partial), "w", format="mp4") as container:
        stream = container.add_stream(codec, rate=fps)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")))
        container.mux(stream.encode())
    partial.replace(path)
    return path
