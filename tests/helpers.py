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

from featcache.sample.rlds import write_tfrecord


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
    """A LeRobot v2.0 or v2.1 dataset as lerobot 0.3 writes it (``featcache.sample.lerobot_v2``) of ``lengths``
    episodes: frames ``frame_of(episode, frame, camera number) → [H, W, 3]`` uint8 (default ``v2_frame``'s), random
    actions and states, two tasks taken in turn."""
    from featcache.sample.episodes import SampleEpisode
    from featcache.sample.lerobot_v2 import write_v2_episodes

    make = frame_of or (lambda e, f, n: v2_frame(e, f, size, n))
    tasks = ["pick up the red block", "put the cube in the bowl"]
    rng = np.random.default_rng(0)
    episodes = []
    for episode, length in enumerate(lengths):
        actions = rng.uniform(-1, 1, (length, 7)).astype(np.float32)
        states = rng.uniform(-1, 1, (length, 8)).astype(np.float32)
        frames = {camera: np.stack([make(episode, f, number) for f in range(length)])
                  for number, camera in enumerate(cameras)}  # fmt: skip
        episodes.append(SampleEpisode(episode, tasks[episode % len(tasks)], frames, states, actions))
    return write_v2_episodes(root, version, episodes, cameras, fps=fps, chunks_size=chunks_size)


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
