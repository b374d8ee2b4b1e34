"""Bad input: a clear one-line error naming the file or episode, a non-zero exit, and rows already written intact."""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from featcache.cli import main
from featcache.sample import scheduling_kept
from featcache.store import open_store
from tests.reliability.conftest import (
    FRAMES_PER_SHARD,
    TOP,
    WRIST,
    assert_records_match_bytes,
    partial_store,
    written_state,
)


def extract_cli(dataset: Path, out: Path, *extra: str):
    args = [
        "extract", "--root", str(dataset), "--teacher", "vggt-tiny", "--random-init", "--seed", "1", "--grid", "4x4",
        "--frames-per-shard", str(FRAMES_PER_SHARD), "--out", str(out), *extra,
    ]  # fmt: skip
    return CliRunner().invoke(main, args, catch_exceptions=False)


def video_file(dataset: Path, camera: str = TOP) -> Path:
    return next((dataset / "videos" / camera).rglob("*.mp4"))


def data_file(dataset: Path) -> Path:
    return next((dataset / "data").rglob("*.parquet"))


def reencode(path: Path, keep: int | None = None, size: tuple[int, int] | None = None) -> None:
    """Write ``path`` again with only its first ``keep`` frames, or resized to ``size`` (height, width)."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        fps = stream.average_rate or Fraction(10)
        frames = [frame.to_ndarray(format="rgb24") for frame in container.decode(stream)]
    frames = frames[:keep] if keep is not None else frames
    if size is not None:
        frames = [cv2.resize(frame, (size[1], size[0])) for frame in frames]
    with scheduling_kept(), av.open(str(path), "w") as container:
        stream = container.add_stream("libsvtav1", rate=fps)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def one_line_error(result, *fragments: str, code: int = 3) -> None:
    assert result.exit_code == code, result.output
    error = [line for line in result.output.splitlines() if line.startswith("Error:")]
    assert len(error) == 1 and "Traceback" not in result.output, result.output
    for fragment in fragments:
        assert fragment in error[0], error[0]


def damage_after_partial_run(monkeypatch, dataset, tiny_teacher, tmp_path, damage) -> tuple[Path, dict]:
    out = partial_store(monkeypatch, dataset, tiny_teacher, tmp_path / "store.zarr", shards=2)
    before = written_state(out)
    damage(dataset)
    return out, before


def extract_damaged(dataset: Path, out: Path, damaged: Path):
    """The run after a file the store's shards were decoded from was damaged: refused as changed content (exit 2,
    naming the file, nothing touched); then the rebuild, which decodes the damaged file."""
    one_line_error(extract_cli(dataset, out), "changed since store", str(damaged.relative_to(dataset)), code=2)
    return extract_cli(dataset, out, "--overwrite")


def assert_untouched(out: Path, before: dict) -> None:
    assert {k: v for k, v in written_state(out).items() if k in before} == before
    assert_records_match_bytes(out)
    assert open_store(out).published is None  # nothing incomplete is ever published


def test_truncated_mp4(monkeypatch, dataset, tiny_teacher, tmp_path):
    def truncate(ds):
        path = video_file(ds)
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])

    out, before = damage_after_partial_run(monkeypatch, dataset, tiny_teacher, tmp_path, truncate)
    result = extract_damaged(dataset, out, video_file(dataset))
    one_line_error(result, str(video_file(dataset)), "episode", f"camera {TOP}")
    assert_untouched(out, before)


def test_corrupt_mp4_header(monkeypatch, dataset, tiny_teacher, tmp_path):
    def scramble(ds):
        path = video_file(ds)
        data = bytearray(path.read_bytes())
        data[:64] = bytes(64)
        path.write_bytes(bytes(data))

    out, before = damage_after_partial_run(monkeypatch, dataset, tiny_teacher, tmp_path, scramble)
    one_line_error(extract_damaged(dataset, out, video_file(dataset)), f"cannot decode {video_file(dataset)}", "episode")
    assert_untouched(out, before)


def test_missing_video_file(monkeypatch, dataset, tiny_teacher, tmp_path):
    path = video_file(dataset)
    out, before = damage_after_partial_run(monkeypatch, dataset, tiny_teacher, tmp_path, lambda ds: path.unlink())
    one_line_error(extract_damaged(dataset, out, path), f"video file missing: {path}", "(episode 0, camera")
    assert_untouched(out, before)


def test_corrupt_data_parquet(monkeypatch, dataset, tiny_teacher, tmp_path):
    path = data_file(dataset)
    out, before = damage_after_partial_run(
        monkeypatch, dataset, tiny_teacher, tmp_path, lambda ds: path.write_bytes(b"PAR1 not really parquet")
    )
    # The shards written before hold only the video camera's frames: nothing of the parquet was recorded yet.
    one_line_error(extract_cli(dataset, out), f"cannot read {path}", f"camera {WRIST}")
    assert_untouched(out, before)


def test_video_with_fewer_frames_than_the_metadata(monkeypatch, dataset, tiny_teacher, tmp_path):
    # 19 frames in all: the last episode (frames 15..18) loses its last two.
    out, before = damage_after_partial_run(
        monkeypatch, dataset, tiny_teacher, tmp_path, lambda ds: reencode(video_file(ds), keep=17)
    )
    one_line_error(extract_damaged(dataset, out, video_file(dataset)), "episode 3, camera",
                   "the video has only 2 of the 4 frames the metadata promises")  # fmt: skip
    assert_untouched(out, before)


def test_frames_of_another_resolution(monkeypatch, dataset, tiny_teacher, tmp_path):
    out, before = damage_after_partial_run(
        monkeypatch, dataset, tiny_teacher, tmp_path, lambda ds: reencode(video_file(ds), size=(80, 96))
    )
    one_line_error(extract_damaged(dataset, out, video_file(dataset)), "episode 0, camera",
                   "frames are 80x96, the dataset declares 64x80")  # fmt: skip
    assert_untouched(out, before)


def test_not_a_dataset_folder(tmp_path):
    (tmp_path / "photos").mkdir()
    result = extract_cli(tmp_path / "photos", tmp_path / "s.zarr")
    one_line_error(result, f"{tmp_path / 'photos'} is not a LeRobot dataset", code=2)
    assert not (tmp_path / "s.zarr").exists()


def test_a_v2_label_without_v2s_metadata_names_the_missing_file(dataset, tmp_path):
    info_path = dataset / "meta" / "info.json"
    info_path.write_text(json.dumps(json.loads(info_path.read_text()) | {"codebase_version": "v2.1"}))
    one_line_error(extract_cli(dataset, tmp_path / "s.zarr"), "meta/episodes.jsonl is missing", code=2)


def test_unknown_camera(dataset, tmp_path):
    result = extract_cli(dataset, tmp_path / "s.zarr", "--camera", "observation.images.side")
    one_line_error(result, "unknown camera observation.images.side", code=2)


def test_weights_that_do_not_fit_the_config(reference_dir, dataset, tmp_path):
    args = [
        "extract", "--root", str(dataset), "--teacher", "vggt-1b", "--out", str(tmp_path / "s.zarr"),
        "--teacher-weights", str(reference_dir / "vggt_tiny_ref_a.weights.safetensors"),
    ]  # fmt: skip
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    one_line_error(result, "does not fit the teacher config", "mis-shaped", code=2)
    assert not (tmp_path / "s.zarr").exists()


def corrupt_images_of_episode(dataset: Path, episode: int) -> None:
    path = data_file(dataset)
    table = pq.read_table(path)
    images = table.column(WRIST).to_pylist()
    episodes = table.column("episode_index").to_pylist()
    damaged = [{"bytes": b"not a png", "path": i["path"]} if e == episode else i for i, e in zip(images, episodes, strict=True)]
    column = table.schema.get_field_index(WRIST)
    pq.write_table(table.set_column(column, table.schema.field(WRIST), pa.array(damaged, table.schema.field(WRIST).type)), path)


def test_skip_episode_quarantines_and_publishes_the_rest(dataset, tmp_path):
    corrupt_images_of_episode(dataset, episode=2)
    out, summary_path = tmp_path / "s.zarr", tmp_path / "summary.json"
    failing = extract_cli(dataset, tmp_path / "failing.zarr")
    one_line_error(failing, "episode 2", "image bytes cannot be decoded")
    result = extract_cli(dataset, out, "--on-error", "skip-episode", "--summary", str(summary_path))
    assert result.exit_code == 0, result.output
    summary = json.loads(summary_path.read_text())
    assert [(q["camera"], q["episode"]) for q in summary["quarantined"]] == [(WRIST, 2)]
    store = open_store(out)
    assert store.is_complete and [q.episode for q in store.quarantine] == [2]
    with pytest.raises(KeyError, match="episode 2 is quarantined"):
        store.targets(WRIST, [9])  # episode 2 holds frames 8..14
    assert store.targets(WRIST, [7, 15]).shape == (2, 16, 128)
    assert store.targets(TOP, [9]).shape == (1, 16, 128)  # the other camera decoded it fine
    assert np.isfinite(store.targets(TOP, range(19)).astype(np.float32)).all()
    verify = CliRunner().invoke(main, ["verify", str(out)], catch_exceptions=False)
    assert verify.exit_code == 0, verify.output
    from glad_train.data import open_paired

    paired = open_paired(str(out), root=str(dataset), camera=WRIST)  # training leaves the episode out
    assert paired.quarantined == {2} and paired.usable([0, 1, 2, 3]) == [0, 1, 3]


@pytest.mark.parametrize("device", ["cuda", "cuda:1"])
def test_a_cuda_device_this_machine_lacks_is_refused_before_any_work(dataset, tmp_path, monkeypatch, device):
    import torch

    monkeypatch.setattr(torch.cuda, "device_count", lambda: 0 if device == "cuda" else 1)
    out = tmp_path / "s.zarr"
    result = extract_cli(dataset, out, "--device", device, "--workers", "8")
    one_line_error(result, f"--device {device}: ", code=2)
    assert not out.exists()  # nothing recorded: the corrected run on the CPU is not refused
    assert extract_cli(dataset, out).exit_code == 0


def test_out_naming_the_current_folder_is_one_line_and_writes_nothing(dataset, tmp_path, monkeypatch):
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)
    result = extract_cli(dataset, Path("."))
    one_line_error(result, f"{here} exists and is not a featcache store", "choose another --out", code=2)
    assert list(here.iterdir()) == [] and not (tmp_path / ".lock").exists()


def test_a_corrupt_episodes_parquet_is_one_line(dataset, tmp_path):
    (episodes,) = (dataset / "meta" / "episodes").glob("*/*.parquet")
    data = bytearray(episodes.read_bytes())
    data[4:200] = b"x" * 196  # its first page: pyarrow's message for it spans two lines
    episodes.write_bytes(bytes(data))
    result = extract_cli(dataset, tmp_path / "s.zarr")
    one_line_error(result, f"cannot read LeRobot dataset {dataset}: its episode metadata: ", code=2)
    assert result.output.strip().splitlines()[-1].startswith("Error:")  # nothing of the message on a line after it
    assert not (tmp_path / "s.zarr").exists()
