"""Writing sample episodes in LeRobot's v2.0 and v2.1 layouts, as lerobot 0.3 wrote them (lerobot 0.6 writes only
v3.0): ``meta/info.json``, ``episodes.jsonl``, ``tasks.jsonl``, ``episodes_stats.jsonl`` (v2.1) or ``stats.json``
(v2.0), one parquet file per episode, one AV1 mp4 per episode and video camera, image cameras as PNG in the parquet."""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from featcache.sample.episodes import SampleEpisode

__all__ = ["V2_DATA_PATH", "V2_VERSIONS", "V2_VIDEO_PATH", "write_v2_episodes"]

V2_VERSIONS = ("v2.0", "v2.1")
V2_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V2_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
_PNG_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def _encode_video(path: Path, frames: np.ndarray, fps: int) -> None:
    import av

    from featcache.sample.dataset import scheduling_kept

    path.parent.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1's settings banner, forty lines per video otherwise
    with scheduling_kept(), av.open(str(path), "w") as container:
        stream = container.add_stream("libsvtav1", rate=fps, options={"g": "2"})
        stream.height, stream.width, stream.pix_fmt = frames.shape[1], frames.shape[2], "yuv420p"
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode())


def _png_column(frames: np.ndarray) -> pa.Array:
    import cv2

    encoded = [cv2.imencode(".png", cv2.cvtColor(f, cv2.COLOR_RGB2BGR))[1].tobytes() for f in frames]
    return pa.array([{"bytes": b, "path": f"frame_{i:06d}.png"} for i, b in enumerate(encoded)], _PNG_STRUCT)


def _stats(values: np.ndarray) -> dict:
    return {"min": values.min(0).tolist(), "max": values.max(0).tolist(), "mean": values.mean(0).tolist(),
            "std": values.std(0).tolist(), "count": [len(values)]}  # fmt: skip


def write_v2_episodes(root: Path, version: str, episodes: Iterable[SampleEpisode], cameras: Mapping[str, str],
                      fps: int = 10, chunks_size: int = 1000, robot_type: str = "sample") -> Path:  # fmt: skip
    """Write ``episodes`` to ``root`` in the ``version`` layout; ``cameras`` maps each camera to "video" or "image"."""
    if version not in V2_VERSIONS:
        raise ValueError(f"version must be one of {', '.join(V2_VERSIONS)}, got {version!r}")
    tasks: list[str] = []
    listed, stats, start, shape = [], [], 0, None
    every: dict[str, list[np.ndarray]] = {"action": [], "observation.state": []}
    for episode in episodes:
        chunk, length = episode.index // chunks_size, episode.length
        if episode.task not in tasks:
            tasks.append(episode.task)
        columns = {
            "action": pa.array(list(episode.actions), pa.list_(pa.float32(), episode.actions.shape[1])),
            "observation.state": pa.array(list(episode.states), pa.list_(pa.float32(), episode.states.shape[1])),
            "timestamp": pa.array(np.arange(length, dtype=np.float32) / fps),
            "frame_index": pa.array(np.arange(length)),
            "episode_index": pa.array(np.full(length, episode.index)),
            "index": pa.array(np.arange(start, start + length)),
            "task_index": pa.array(np.full(length, tasks.index(episode.task))),
        }
        for camera, storage in cameras.items():
            frames = episode.frames[camera]
            shape = frames.shape[1:]
            if storage == "image":
                columns[camera] = _png_column(frames)
            else:
                video = V2_VIDEO_PATH.format(episode_chunk=chunk, video_key=camera, episode_index=episode.index)
                _encode_video(root / video, frames, fps)
        data = root / V2_DATA_PATH.format(episode_chunk=chunk, episode_index=episode.index)
        data.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(columns), data)
        listed.append({"episode_index": episode.index, "tasks": [episode.task], "length": length})
        every["action"].append(episode.actions)
        every["observation.state"].append(episode.states)
        stats.append({"episode_index": episode.index,
                      "stats": {"action": _stats(episode.actions), "observation.state": _stats(episode.states)}})
        start += length
    features = {camera: {"dtype": storage, "shape": list(shape), "names": ["height", "width", "channels"]}
                for camera, storage in cameras.items()}  # fmt: skip
    features |= {"action": {"dtype": "float32", "shape": [7], "names": None},
                 "observation.state": {"dtype": "float32", "shape": [8], "names": None}}  # fmt: skip
    for name, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                        ("index", "int64"), ("task_index", "int64")):  # fmt: skip
        features[name] = {"dtype": dtype, "shape": [1], "names": None}
    videos = list(cameras.values()).count("video")
    info = {"codebase_version": version, "robot_type": robot_type, "total_episodes": len(listed),
            "total_frames": start, "total_tasks": len(tasks), "total_videos": len(listed) * videos,
            "total_chunks": (len(listed) - 1) // chunks_size + 1, "chunks_size": chunks_size, "fps": fps,
            "splits": {"train": f"0:{len(listed)}"}, "data_path": V2_DATA_PATH,
            "video_path": V2_VIDEO_PATH if videos else None, "features": features}  # fmt: skip
    meta = root / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    (meta / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in listed))
    (meta / "tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                              for i, t in enumerate(tasks)))  # fmt: skip
    if version == "v2.1":
        (meta / "episodes_stats.jsonl").write_text("".join(json.dumps(s) + "\n" for s in stats))
    else:
        (meta / "stats.json").write_text(json.dumps({k: _stats(np.concatenate(v)) for k, v in every.items()}))
    return root
