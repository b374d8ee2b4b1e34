"""Small helpers shared by test modules."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def tiny_lam_config():
    """A small latent action model's configuration."""
    from featcache.teachers.lam import LAMConfig

    return LAMConfig(model_dim=32, latent_dim=8, enc_blocks=1, dec_blocks=1, num_heads=2, dino_depth=1)


def lerobot_frames(root: Path, camera: str, indices: list[int]) -> np.ndarray:
    """Frames decoded independently, through lerobot's own per-item access: ``[k, H, W, 3]`` uint8."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/sample", root=root, video_backend="pyav")
    images = [dataset[i][camera] for i in indices]
    return np.stack([(image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for image in images])


def stop_after(monkeypatch, shards: int, error: BaseException | None = None) -> None:
    """Make in-process runs fail (by default: stop, as if interrupted) from their ``shards + 1``-th task on; tasks run
    in threads, so they are counted atomically."""
    import itertools

    import featcache.runner.task as tasks

    real, started = tasks.run_unit, itertools.count()

    def run_unit(job, unit):
        if next(started) >= shards:
            raise error if error is not None else KeyboardInterrupt
        return real(job, unit)

    monkeypatch.setattr(tasks, "run_unit", run_unit)


def rename_task(root: Path, episode: int, task: str) -> None:
    """Give ``episode`` another task in the episodes metadata, as a user relabelling the data would."""
    path = next((root / "meta" / "episodes").glob("*/*.parquet"))
    table = pq.read_table(path)
    tasks = table.column("tasks").to_pylist()
    tasks[episode] = [task]
    column = table.schema.get_field_index("tasks")
    pq.write_table(table.set_column(column, table.schema.field(column), pa.array(tasks, table.schema.field(column).type)), path)


def insert_empty_episode(root: Path, position: int) -> None:
    """Make episode ``position`` of a LeRobot v3.0 dataset one without frames (the episodes from it on renumbered),
    as a recorder that saved an empty episode leaves it."""
    import json

    import pyarrow.compute as pc

    path = next((root / "meta" / "episodes").glob("*/*.parquet"))
    table = pq.read_table(path)
    rows = table.to_pylist()
    empty = dict(rows[min(position, len(rows) - 1)])
    before = rows[position - 1] if position > 0 else None
    empty |= {"length": 0, "tasks": empty["tasks"]}
    empty["dataset_from_index"] = empty["dataset_to_index"] = before["dataset_to_index"] if before else 0
    for key in empty:
        if key.endswith("_timestamp"):
            empty[key] = before[key.replace("from_", "to_")] if before else 0.0
    rows.insert(position, empty)
    for index, row in enumerate(rows):
        row["episode_index"] = index
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), path)
    for data in sorted((root / "data").rglob("*.parquet")):
        frames = pq.read_table(data)
        episodes = frames.column("episode_index")
        shifted = pc.if_else(pc.greater_equal(episodes, position), pc.add(episodes, 1), episodes)
        column = frames.schema.get_field_index("episode_index")
        pq.write_table(frames.set_column(column, frames.schema.field(column), shifted), data)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["total_episodes"] += 1
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))


@contextmanager
def lock_held_elsewhere(store: str | Path) -> Iterator[subprocess.Popen]:
    """Another live process holding the store's lock, killed on leaving."""
    holder = subprocess.Popen(
        [sys.executable, "-c", "import time; from featcache.store import StoreLock; "
         f"StoreLock({str(store)!r}).acquire(); print('held', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        yield holder
    finally:
        holder.kill()
        holder.wait()


def v2_frame(episode: int, frame: int, size: tuple[int, int], camera: int = 0) -> np.ndarray:
    """A frame of ``write_v2_dataset``'s: a gradient and a square that moves with the frame, per camera."""
    height, width = size
    image = np.zeros((height, width, 3), dtype=np.uint8)
    image[..., 0] = np.linspace(0, 255, width, dtype=np.uint8)[None]
    image[..., 1] = (40 * episode + 90 * camera) % 256
    top, left = (3 * frame) % (height - 8), (5 * frame + 7 * episode) % (width - 8)
    image[top : top + 8, left : left + 8, 2] = 255
    return image


def write_v2_dataset(root: Path, version: str, lengths: list[int], cameras: dict[str, str],
                     size: tuple[int, int] = (48, 64), fps: int = 10, chunks_size: int = 1000,
                     frame_of=None) -> Path:  # fmt: skip
    """A LeRobot v2.0 or v2.1 dataset as lerobot 0.3 writes it (no lerobot 0.6 can): ``meta/info.json``,
    ``episodes.jsonl``, ``tasks.jsonl`` and ``episodes_stats.jsonl`` (v2.1) or ``stats.json`` (v2.0), one parquet per
    episode and one AV1 mp4 per episode and video camera, image cameras as PNG bytes in the parquet. ``frame_of``:
    ``(episode, frame, camera number) → [H, W, 3]`` uint8, default ``v2_frame``'s."""
    import json

    import av
    import cv2

    from featcache.sample import scheduling_kept

    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1's settings banner, forty lines per video otherwise
    height, width = size
    camera_feature = {"shape": [height, width, 3], "names": ["height", "width", "channels"]}
    features = {key: {"dtype": storage} | camera_feature for key, storage in cameras.items()}
    features |= {"action": {"dtype": "float32", "shape": [7], "names": None},
                 "observation.state": {"dtype": "float32", "shape": [8], "names": None}}
    for name, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                        ("index", "int64"), ("task_index", "int64")):
        features[name] = {"dtype": dtype, "shape": [1], "names": None}
    tasks = ["pick up the red block", "put the cube in the bowl"]
    data_path = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    video_path = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    rng = np.random.default_rng(0)
    episodes, stats, start = [], [], 0
    for episode, length in enumerate(lengths):
        chunk = episode // chunks_size
        actions = rng.uniform(-1, 1, (length, 7)).astype(np.float32)
        states = rng.uniform(-1, 1, (length, 8)).astype(np.float32)
        columns = {"action": pa.array(list(actions), pa.list_(pa.float32(), 7)),
                   "observation.state": pa.array(list(states), pa.list_(pa.float32(), 8)),
                   "timestamp": pa.array(np.arange(length, dtype=np.float32) / fps),
                   "frame_index": pa.array(np.arange(length)), "episode_index": pa.array(np.full(length, episode)),
                   "index": pa.array(np.arange(start, start + length)),
                   "task_index": pa.array(np.full(length, episode % len(tasks)))}
        for number, (camera, storage) in enumerate(cameras.items()):
            make = frame_of or (lambda e, f, n: v2_frame(e, f, size, n))
            frames = [make(episode, f, number) for f in range(length)]
            if storage == "image":
                png = [cv2.imencode(".png", cv2.cvtColor(f, cv2.COLOR_RGB2BGR))[1].tobytes() for f in frames]
                columns[camera] = pa.array([{"bytes": b, "path": f"frame_{i:06d}.png"} for i, b in enumerate(png)],
                                           pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
                continue
            path = root / video_path.format(episode_chunk=chunk, video_key=camera, episode_index=episode)
            path.parent.mkdir(parents=True, exist_ok=True)
            with scheduling_kept(), av.open(str(path), "w") as container:
                stream = container.add_stream("libsvtav1", rate=fps, options={"g": "2"})
                stream.height, stream.width, stream.pix_fmt = height, width, "yuv420p"
                for frame in frames:
                    for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                        container.mux(packet)
                for packet in stream.encode():
                    container.mux(packet)
        path = root / data_path.format(episode_chunk=chunk, episode_index=episode)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(columns), path)
        episodes.append({"episode_index": episode, "tasks": [tasks[episode % len(tasks)]], "length": length})
        stats.append({"episode_index": episode, "stats": {
            name: {"min": v.min(0).tolist(), "max": v.max(0).tolist(), "mean": v.mean(0).tolist(),
                   "std": v.std(0).tolist(), "count": [length]} for name, v in (("action", actions),
                                                                                ("observation.state", states))}})
        start += length
    meta = root / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    info = {"codebase_version": version, "robot_type": "sample", "total_episodes": len(lengths),
            "total_frames": start, "total_tasks": len(tasks), "total_videos": len(lengths) * list(cameras.values()).count("video"),
            "total_chunks": (len(lengths) - 1) // chunks_size + 1, "chunks_size": chunks_size, "fps": fps,
            "splits": {"train": f"0:{len(lengths)}"}, "data_path": data_path,
            "video_path": video_path if "video" in cameras.values() else None, "features": features}
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    (meta / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
    (meta / "tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                              for i, t in enumerate(tasks)))
    if version == "v2.1":
        (meta / "episodes_stats.jsonl").write_text("".join(json.dumps(s) + "\n" for s in stats))
    else:
        (meta / "stats.json").write_text(json.dumps({k: v for k, v in stats[0]["stats"].items()}))
    return root


def example_classes():
    """tf.train.Example's messages, declared here from example.proto and feature.proto (no TensorFlow): protobuf's
    own encoder, independent of featcache's parser."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    F = descriptor_pb2.FieldDescriptorProto
    proto = descriptor_pb2.FileDescriptorProto(name="example_test.proto", package="tensorflow", syntax="proto3")

    def message(name: str, *fields: tuple[str, int, int, int, str]) -> descriptor_pb2.DescriptorProto:
        msg = proto.message_type.add(name=name)
        for field_name, number, kind, label, type_name in fields:
            msg.field.add(name=field_name, number=number, type=kind, label=label, type_name=type_name or None)
        return msg

    repeated, optional = F.LABEL_REPEATED, F.LABEL_OPTIONAL
    message("BytesList", ("value", 1, F.TYPE_BYTES, repeated, ""))
    message("FloatList", ("value", 1, F.TYPE_FLOAT, repeated, ""))
    message("Int64List", ("value", 1, F.TYPE_INT64, repeated, ""))
    feature = message("Feature", ("bytes_list", 1, F.TYPE_MESSAGE, optional, ".tensorflow.BytesList"),
                      ("float_list", 2, F.TYPE_MESSAGE, optional, ".tensorflow.FloatList"),
                      ("int64_list", 3, F.TYPE_MESSAGE, optional, ".tensorflow.Int64List"))
    feature.oneof_decl.add(name="kind")
    for field in feature.field:
        field.oneof_index = 0
    features = message("Features", ("feature", 1, F.TYPE_MESSAGE, repeated, ".tensorflow.Features.FeatureEntry"))
    entry = features.nested_type.add(name="FeatureEntry")
    entry.field.add(name="key", number=1, type=F.TYPE_STRING, label=optional)
    entry.field.add(name="value", number=2, type=F.TYPE_MESSAGE, label=optional, type_name=".tensorflow.Feature")
    entry.options.map_entry = True
    message("Example", ("features", 1, F.TYPE_MESSAGE, optional, ".tensorflow.Features"))
    pool = descriptor_pool.DescriptorPool()
    pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("tensorflow.Example"))


def an_example(values: dict) -> bytes:
    example = example_classes()()
    for key, value in values.items():
        feature = example.features.feature[key]
        if isinstance(value, list):
            feature.bytes_list.value.extend(value)
        elif value.dtype.kind == "f":
            feature.float_list.value.extend(value.tolist())
        else:
            feature.int64_list.value.extend(value.tolist())
    return example.SerializeToString()


def write_tfrecord(path: Path, records: list[bytes]) -> None:
    """A TFRecord file of ``records``, framed as TensorFlow frames them."""
    import struct

    from featcache.sources.rlds.tfrecord import masked_crc

    with open(path, "wb") as f:
        for data in records:
            length = struct.pack("<Q", len(data))
            f.write(length + struct.pack("<I", masked_crc(length)) + data + struct.pack("<I", masked_crc(data)))


def write_rlds_dataset(root: Path, shards: list[list[int]], cameras: tuple[str, ...] = ("image", "wrist_image"),
                       size: tuple[int, int] = (48, 64), name: str = "sample_rlds", frame_of=None) -> Path:
    """An RLDS folder as TFDS writes it: ``dataset_info.json``, ``features.json`` and one shard per list of
    ``shards`` (each an episode length), one Example per episode; frames ``frame_of(episode, frame, camera)``
    (default ``v2_frame``'s), as JPEG."""
    import json

    import cv2

    root.mkdir(parents=True, exist_ok=True)
    episode = 0
    for number, lengths in enumerate(shards):
        records = []
        for length in lengths:
            values: dict = {}
            for camera_number, camera in enumerate(cameras):
                frames = [v2_frame(episode, f, size, camera_number) if frame_of is None else frame_of(episode, f, camera)
                          for f in range(length)]
                values[f"steps/observation/{camera}"] = [
                    cv2.imencode(".jpg", cv2.cvtColor(f, cv2.COLOR_RGB2BGR))[1].tobytes() for f in frames]
            values["steps/action"] = np.arange(length * 7, dtype=np.float32) / 100
            values["steps/language_instruction"] = [f"task {episode % 2}".encode()] * length
            values["steps/is_first"] = np.array([1] + [0] * (length - 1))
            values["steps/is_last"] = np.array([0] * (length - 1) + [1])
            values["episode_metadata/file_path"] = [f"episode_{episode}.npy".encode()]
            records.append(an_example(values))
            episode += 1
        write_tfrecord(root / f"{name}-train.tfrecord-{number:05d}-of-{len(shards):05d}", records)
    info = {"name": name, "version": "1.0.0",
            "splits": [{"name": "train", "shardLengths": [str(len(lengths)) for lengths in shards]}]}
    (root / "dataset_info.json").write_text(json.dumps(info))
    (root / "features.json").write_text(json.dumps({"featuresDict": {"features": {}}}))
    return root
