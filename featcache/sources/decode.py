"""Sequential decoding: a run of consecutive frames of one video, or PNG bytes of one parquet episode."""

from __future__ import annotations

from pathlib import Path

import av
import cv2
import numpy as np

from featcache.errors import SourceError

__all__ = ["decode_video_run", "decode_png"]


def decode_video_run(
    path: Path, first_timestamp: float, fps: float, count: int, what: str, first: int = 0, total: int | None = None
) -> np.ndarray:
    """``count`` consecutive frames starting at ``first_timestamp`` (seconds) as ``[count, H, W, 3]`` uint8.

    Seeks once to the keyframe before the first frame, then decodes forward: each frame is decoded once, which
    is what makes this several times faster than random access per item. ``first`` (the first frame's position
    in its episode) and ``total`` (the episode's length) make errors speak of the episode's frames.
    """
    frames: list[np.ndarray] = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            container.seek(max(int(first_timestamp / stream.time_base), 0), stream=stream, backward=True)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                position = round((float(frame.pts * stream.time_base) - first_timestamp) * fps)
                if position < 0:
                    continue
                if position != len(frames):
                    raise SourceError(
                        f"{path}: {what}: frame {first + len(frames)} missing from the video "
                        f"(found frame {first + position} next)"
                    )
                frames.append(frame.to_ndarray(format="rgb24"))
                if len(frames) == count:
                    break
    except FileNotFoundError:
        raise SourceError(f"video file missing: {path} ({what})") from None
    except av.FFmpegError as err:
        raise SourceError(f"cannot decode {path} ({what}): {err}") from None
    if len(frames) < count:
        promised = first + count if total is None else total
        raise SourceError(
            f"{path}: {what}: the video has only {first + len(frames)} of the {promised} frames the metadata promises"
        )
    return np.stack(frames)


def decode_png(data: bytes, what: str) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise SourceError(f"{what}: image bytes cannot be decoded")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
