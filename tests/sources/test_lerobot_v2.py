"""LeRobot v2.0 and v2.1 read natively: the same rows, episodes, tasks and decoded frames as lerobot 0.6.1's own
conversion to v3.0 gives, so a store extracted from a v2.1 copy is byte-identical to one extracted from its
conversion; what real copies hold is tolerated; what cannot be read is one line."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from featcache.cli import main
from featcache.runner import ExtractOptions, extract
from featcache.sources import SourceSpec, open_source
from featcache.store import open_store
from tests.helpers import write_v2_dataset

CAMERAS = {"observation.images.top": "video", "observation.images.wrist": "image"}
LENGTHS = [5, 7, 4]


@pytest.fixture(scope="module")
def v21(tmp_path_factory) -> Path:
    return write_v2_dataset(tmp_path_factory.mktemp("v2") / "v21", "v2.1", LENGTHS, CAMERAS)


@pytest.fixture(scope="module")
def converted(v21, tmp_path_factory) -> Path:
    """``v21`` converted by lerobot 0.6.1's own converter."""
    from lerobot.scripts.convert_dataset_v21_to_v30 import convert_dataset

    root = Path(shutil.copytree(v21, tmp_path_factory.mktemp("v30") / "converted"))
    convert_dataset("local/converted", root=str(root), push_to_hub=False)
    return root


def test_rows_episodes_tasks_and_frames_equal_lerobots_conversion(v21, converted):
    native, v30 = open_source(SourceSpec(root=str(v21))).info, open_source(SourceSpec(root=str(converted))).info
    assert (native.codebase_version, v30.codebase_version) == ("v2.1", "v3.0")
    assert native.episodes == v30.episodes and native.fps == v30.fps and native.cameras == v30.cameras
    assert native.camera_storage == v30.camera_storage and native.frame_shapes == v30.frame_shapes
    assert [e.start for e in native.episodes] == [0, 5, 12]
    for path in (v21, converted):
        index = np.concatenate([pq.read_table(p, columns=["index"]).column(0).to_numpy()
                                for p in sorted((path / "data").rglob("*.parquet"))])  # fmt: skip
        assert index.tolist() == list(range(sum(LENGTHS)))
    sources = [open_source(SourceSpec(root=str(path))) for path in (v21, converted)]
    for camera in CAMERAS:
        for a, b in zip(sources[0].info.episodes, sources[1].info.episodes, strict=True):
            assert np.array_equal(sources[0].frames(camera, a, 0, a.length), sources[1].frames(camera, b, 0, b.length))
        # A run of frames inside an episode, as a shard that starts mid-episode decodes it.
        episode = sources[0].info.episodes[1]
        assert np.array_equal(sources[0].frames(camera, episode, 2, 6), sources[1].frames(camera, episode, 2, 6))


def test_a_store_from_a_v21_copy_is_byte_identical_to_one_from_its_conversion(v21, converted, tiny_teacher,
                                                                             tmp_path):  # fmt: skip
    stores = []
    for name, root in (("native", v21), ("converted", converted)):
        summary = extract(SourceSpec(root=str(root)), tiny_teacher,
                          ExtractOptions(out=str(tmp_path / f"{name}.zarr"), frames_per_shard=4, progress=False))
        assert summary.published
        stores.append(Path(summary.store))
    shards = [{str(p.relative_to(s)): p.read_bytes() for p in sorted(s.glob("*/features/c/**/*")) if p.is_file()}
              for s in stores]  # fmt: skip
    assert shards[0] and shards[0] == shards[1]
    native = open_store(stores[0])
    assert native.provenance.dataset.codebase_version == "v2.1"
    assert native.episode_index().tolist() == open_store(stores[1]).episode_index().tolist()
    record = json.loads((stores[0] / "observation.images.top" / "features" / "_records" / "00000001.json").read_text())  # frames 4..7
    assert list(record["sources"]) == ["videos/chunk-000/observation.images.top/episode_000000.mp4",
                                       "videos/chunk-000/observation.images.top/episode_000001.mp4"]


def test_v20_is_read_as_v21_is(v21, tmp_path):
    v20 = write_v2_dataset(tmp_path / "v20", "v2.0", LENGTHS, CAMERAS)
    assert (v20 / "meta" / "stats.json").is_file() and not (v20 / "meta" / "episodes_stats.jsonl").exists()
    a, b = open_source(SourceSpec(root=str(v20))), open_source(SourceSpec(root=str(v21)))
    assert a.info.episodes == b.info.episodes and a.info.codebase_version == "v2.0"
    for camera in CAMERAS:
        assert np.array_equal(a.frames(camera, a.info.episodes[2], 0, 4), b.frames(camera, b.info.episodes[2], 0, 4))


def test_what_real_copies_hold_is_tolerated(v21, tmp_path):
    root = Path(shutil.copytree(v21, tmp_path / "lenient"))
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["codebase_version"], info["fps"] = "2.1", 10.0
    top = info["features"]["observation.images.top"]
    top["video_info"] = {"video.fps": 10.0}  # the v1 → v2 converter's name for `info`
    info["features"]["observation.images.wrist"] |= {"shape": [3, 48, 64], "names": None}  # channels first
    info_path.write_text(json.dumps(info))
    data = root / "data" / "chunk-000" / "episode_000001.parquet"
    table = pq.read_table(data)
    pq.write_table(table.append_column("next.done", pa.array([False] * table.num_rows)), data)  # undeclared
    source = open_source(SourceSpec(root=str(root)))
    assert source.info.frame_shapes["observation.images.wrist"] == (48, 64) and source.info.fps == 10.0
    reference = open_source(SourceSpec(root=str(v21)))
    episode = source.info.episodes[1]
    for camera in CAMERAS:
        assert np.array_equal(source.frames(camera, episode, 0, 7), reference.frames(camera, episode, 0, 7))


def _extract_cli(root: Path, out: Path):
    return CliRunner().invoke(main, ["extract", "--root", str(root), "--teacher", "vggt-tiny", "--random-init",
                                     "--grid", "4x4", "--out", str(out)], catch_exceptions=False)  # fmt: skip


def _renumber(root: Path) -> None:
    path = root / "meta" / "episodes.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    rows[2]["episode_index"] = 5
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def _version(version: str):
    def damage(root: Path) -> None:
        path = root / "meta" / "info.json"
        path.write_text(json.dumps(json.loads(path.read_text()) | {"codebase_version": version}))
    return damage


@pytest.mark.parametrize("damage, message", [
    (_version("v1.6"), "is a LeRobot v1.6 dataset; featcache reads v2.0, v2.1 and v3.0"),
    (_renumber, "episode indices are not 0..N-1 (found 5 where 2 belongs)"),
    (lambda root: (root / "videos/chunk-000/observation.images.top/episode_000001.mp4").unlink(),
     "episode_000001.mp4 is missing (episode 1 of"),
], ids=["v1", "non-contiguous", "missing mp4"])
def test_what_cannot_be_read_is_one_line_exit_2_and_no_store(v21, tmp_path, damage, message):
    root = Path(shutil.copytree(v21, tmp_path / "broken"))
    damage(root)
    result = _extract_cli(root, tmp_path / "s.zarr")
    errors = [line for line in result.output.splitlines() if line.startswith("Error:")]
    assert result.exit_code == 2 and len(errors) == 1 and message in errors[0], result.output
    assert not (tmp_path / "s.zarr").exists()


def test_an_episode_whose_parquet_disagrees_with_episodes_jsonl_is_named(v21, tmp_path):
    root = Path(shutil.copytree(v21, tmp_path / "short"))
    data = root / "data" / "chunk-000" / "episode_000001.parquet"
    pq.write_table(pq.read_table(data).slice(0, 6), data)
    result = _extract_cli(root, tmp_path / "s.zarr")
    errors = [line for line in result.output.splitlines() if line.startswith("Error:")]
    assert result.exit_code == 2 and len(errors) == 1, result.output
    assert "episode_000001.parquet: episode 1 has 6 rows, meta/episodes.jsonl says 7" in errors[0]
    assert not list((tmp_path / "s.zarr").glob("*/features/_records/*.json"))  # found before any shard is computed


def test_training_reads_the_same_rows_as_lerobot_reads_from_the_conversion(v21, converted):
    from glad_train.data.dataset import _open_lerobot, _uint8_hwc, action_bounds

    for camera in CAMERAS:
        native, lerobot = _open_lerobot(str(v21), camera), _open_lerobot(str(converted), camera)
        assert len(native) == len(lerobot) == sum(LENGTHS)
        for index in (0, 4, 5, 11, 15):
            ours, theirs = native[index], lerobot[index]
            assert np.array_equal(_uint8_hwc(ours[camera]), _uint8_hwc(theirs[camera]))  # as items take them
            assert ours["task"] == theirs["task"] and int(ours["episode_index"]) == int(theirs["episode_index"])
            assert int(ours["index"]) == int(theirs["index"]) == index
            assert np.allclose(np.asarray(ours["action"]), theirs["action"].numpy())
    assert np.allclose(action_bounds(str(v21)), action_bounds(str(converted)))


def test_glad_train_pretrains_on_a_v21_dataset(v21, tmp_path):
    from featcache.teachers.registry import resolve_teacher
    from glad_train import PretrainConfig, pretrain

    teacher = resolve_teacher("vggt-tiny", random_init=True, seed=1, grid=(16, 16))
    store = tmp_path / "store.zarr"
    extract(SourceSpec(root=str(v21), cameras=("observation.images.wrist",)), teacher,
            ExtractOptions(out=str(store), frames_per_shard=8, progress=False))  # fmt: skip
    result = pretrain(PretrainConfig(cache=str(store), out=str(tmp_path / "run"), steps=2, batch_size=2,
                                     progress=False, plot=False))  # fmt: skip
    assert result.steps == 2 and result.final["loss"] > 0


def test_presets_set_the_window_univla_uses_and_name_the_cameras_a_dataset_has(v21):
    from featcache.errors import SourceError
    from featcache.options import SourceOptions, TeacherOptions
    from featcache.sources import resolve_source

    libero, bridge = SourceOptions(dataset="libero-spatial", root=str(v21)), SourceOptions(dataset="bridge-orig")
    assert libero.teacher_defaults(TeacherOptions(name="univla-lam")).lam_window == 12
    assert bridge.teacher_defaults(TeacherOptions(name="univla-lam")).lam_window == 10
    assert libero.teacher_defaults(TeacherOptions(name="univla-lam", lam_window=3)).lam_window == 3  # given: kept
    assert libero.teacher_defaults(TeacherOptions(name="vggt-1b")).lam_window is None
    with pytest.raises(SourceError, match="unknown camera observation.images.image in .*; the dataset has: "
                                          "observation.images.top, observation.images.wrist"):  # fmt: skip
        open_source(resolve_source("libero-spatial", root=str(v21)))
