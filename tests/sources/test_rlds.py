"""RLDS folders read without TensorFlow: episodes in TFDS order, frames in step order, the global index the running
step count; the episode index cached; a store from an RLDS folder equal, row for row, to one from a LeRobot dataset
holding the same decoded frames; a damaged record refused by name."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import simplejpeg
from click.testing import CliRunner
from PIL import Image

from featcache.cli import main
from featcache.errors import FeatcacheError, SourceError
from featcache.options import SourceOptions
from featcache.runner import ExtractOptions, extract
from featcache.sources import SourceSpec, open_source
from featcache.sources.rlds import RLDSSource
from featcache.sources.rlds.tfrecord import iter_records, parse_example
from featcache.store import open_store
from tests.conftest import REFERENCE_DIR
from tests.helpers import v2_frame, write_rlds_dataset, write_v2_dataset

SHARDS = [[5, 3], [7]]  # two shards, episodes of different lengths


@pytest.fixture(scope="module")
def rlds(tmp_path_factory) -> Path:
    return write_rlds_dataset(tmp_path_factory.mktemp("rlds") / "sample_rlds" / "1.0.0", SHARDS)


def _as_tensorflow_decodes(data: bytes) -> np.ndarray:
    return simplejpeg.decode_jpeg(bytes(data), colorspace="RGB", fastdct=True, fastupsample=False)


def test_episodes_in_tfds_order_frames_in_step_order(rlds):
    source = open_source(SourceSpec(root=str(rlds)))
    assert isinstance(source, RLDSSource) and source.info.codebase_version == "rlds"
    assert [(e.index, e.start, e.length, e.tasks) for e in source.info.episodes] == [
        (0, 0, 5, ("task 0",)), (1, 5, 3, ("task 1",)), (2, 8, 7, ("task 0",))]
    assert source.info.cameras == ("image", "wrist_image") and source.info.frame_shapes["image"] == (48, 64)
    # Independently: the second shard's only record, its camera's JPEGs decoded one by one.
    shard = sorted(rlds.glob("*.tfrecord-*"))[1]
    (_, data), = list(iter_records(shard))
    expected = np.stack([_as_tensorflow_decodes(b) for b in parse_example(data)["steps/observation/wrist_image"]])
    assert np.array_equal(source.frames("wrist_image", source.info.episodes[2], 0, 7), expected)
    assert np.array_equal(source.frames("wrist_image", source.info.episodes[2], 2, 5), expected[2:5])


def test_jpeg_frames_are_the_frames_tensorflow_decodes(tmp_path):
    """LIBERO renders stored as TFDS stores them (TensorFlow's quality-95 JPEG, which Pillow's encoder reproduces):
    the frames are TensorFlow's own round trip of the render, so resized as UniVLA resizes them they are the policy
    images TensorFlow made (``libero_eval_images_ref_a``), to a level."""
    from safetensors.numpy import load_file

    from featcache.sample.episodes import SampleEpisode
    from featcache.sample.rlds import write_rlds_episodes
    from glad_train.eval.image import jpeg_round_trip, tf_resize

    reference = load_file(REFERENCE_DIR / "libero_eval_images_ref_a.safetensors")
    stored = np.ascontiguousarray(reference["agentview_uint8"][:, ::-1, ::-1])  # LIBERO's RLDS frames: rotated 180°
    steps = len(stored)
    episode = SampleEpisode(0, "put the bowl on the plate", {"agentview": stored},
                            np.zeros((steps, 8), np.float32), np.zeros((steps, 7), np.float32))  # fmt: skip
    root = write_rlds_episodes(tmp_path / "libero" / "1.0.0", [episode], ["agentview"], "libero_reference")
    source = open_source(SourceSpec(root=str(root)))
    frames = source.frames("agentview", source.info.episodes[0], 0, steps)
    for frame, render, policy_image in zip(frames, stored, reference["policy_image_uint8"], strict=True):
        assert np.array_equal(frame, jpeg_round_trip(render))
        assert np.abs(tf_resize(frame).astype(np.int16) - policy_image).max() <= 1


def test_a_store_decoded_another_way_is_refused_as_a_changed_dataset(rlds, tiny_teacher, tmp_path, monkeypatch):
    import featcache.sources.rlds.source as module

    store = str(tmp_path / "s.zarr")
    options = dict(frames_per_shard=4, progress=False)
    with monkeypatch.context() as before:  # as featcache decoded before: Pillow's decoder
        before.setattr(module, "JPEG_DECODER", "Pillow", raising=False)
        before.setattr(simplejpeg, "decode_jpeg", lambda data, **_: np.asarray(Image.open(io.BytesIO(data))))
        extract(SourceSpec(root=str(rlds)), tiny_teacher, ExtractOptions(out=store, **options))
    with pytest.raises(FeatcacheError, match=r"its first 3 episodes are no longer those store"):
        extract(SourceSpec(root=str(rlds)), tiny_teacher, ExtractOptions(out=store, **options))


def test_the_index_is_read_once_and_kept_while_the_shards_stay(rlds, monkeypatch):
    open_source(SourceSpec(root=str(rlds)))
    import featcache.sources.rlds.source as module

    def refuse(path):
        raise AssertionError(f"{path} was indexed again")

    monkeypatch.setattr(module, "_index_shard", refuse)
    assert open_source(SourceSpec(root=str(rlds))).info.num_frames == 15


def test_a_store_from_rlds_equals_one_from_lerobot_with_the_same_frames(rlds, tiny_teacher, tmp_path):
    source = open_source(SourceSpec(root=str(rlds), cameras=("image",)))
    decoded = {e.index: source.frames("image", e, 0, e.length) for e in source.info.episodes}
    lerobot = write_v2_dataset(tmp_path / "lerobot", "v2.1", [5, 3, 7], {"observation.images.image": "image"},
                               frame_of=lambda episode, frame, camera: decoded[episode][frame])  # fmt: skip
    stores = {}
    for name, spec in (("rlds", SourceSpec(root=str(rlds), cameras=("image",))),
                       ("lerobot", SourceSpec(root=str(lerobot)))):  # fmt: skip
        summary = extract(spec, tiny_teacher, ExtractOptions(out=str(tmp_path / f"{name}.zarr"), frames_per_shard=4,
                                                              progress=False))  # fmt: skip
        stores[name] = open_store(summary.store)
    rows = range(15)
    assert np.array_equal(stores["rlds"].targets("image", rows),
                          stores["lerobot"].targets("observation.images.image", rows))
    dataset = stores["rlds"].provenance.dataset
    assert (dataset.codebase_version, dataset.num_episodes, dataset.num_frames) == ("rlds", 3, 15)


def test_a_damaged_record_or_a_missing_shard_is_one_line_exit_2(rlds, tmp_path):
    import shutil

    broken = Path(shutil.copytree(rlds, tmp_path / "broken"))
    shard = sorted(broken.glob("*.tfrecord-*"))[0]
    data = bytearray(shard.read_bytes())
    data[40] ^= 0xFF
    shard.write_bytes(bytes(data))
    args = ["extract", "--root", str(broken), "--teacher", "vggt-tiny", "--random-init", "--grid", "4x4"]
    result = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "s.zarr")], catch_exceptions=False)
    assert result.exit_code == 2 and "record 0 (byte 0): the data's checksum does not match" in result.output
    sorted(broken.glob("*.tfrecord-*"))[1].unlink()
    with pytest.raises(SourceError, match="the train shards are not 00000..N-1 of N"):
        RLDSSource(SourceSpec(root=str(broken)))
    info = json.loads((rlds / "dataset_info.json").read_text())
    assert info["splits"][0]["shardLengths"] == ["2", "1"]


def test_training_reads_rows_of_an_rlds_folder_through_the_source(rlds):
    from glad_train.data.dataset import _open_lerobot, _uint8_hwc

    rows = _open_lerobot(str(rlds), "image")
    assert len(rows) == 15
    row = rows[9]  # episode 2, its second step
    source = open_source(SourceSpec(root=str(rlds)))
    assert (row["index"], row["episode_index"], row["frame_index"], row["task"]) == (9, 2, 1, "task 0")
    assert np.array_equal(_uint8_hwc(row["image"]), source.frames("image", source.info.episodes[2], 1, 2)[0])
    assert np.allclose(row["action"], (np.arange(7 * 7, dtype=np.float32) / 100).reshape(7, 7)[1])


def test_rlds_presets_need_a_folder_and_set_univlas_camera_and_window(rlds):
    from featcache.options import SourceOptions, TeacherOptions
    from featcache.sources import resolve_source

    with pytest.raises(SourceError, match="'libero-spatial-rlds' is an RLDS folder on disk .*give --rlds DIR"):
        resolve_source("libero-spatial-rlds")
    source = open_source(resolve_source("libero-spatial-rlds", root=str(rlds)))
    assert isinstance(source, RLDSSource) and source.info.cameras == ("image",)
    options = SourceOptions(dataset="libero-10-rlds", root=str(rlds))
    assert options.teacher_defaults(TeacherOptions(name="univla-lam")).lam_window == 12
    result = CliRunner().invoke(main, ["datasets"])
    assert result.exit_code == 0 and "bridge-oxe" in result.output and "(a local RLDS folder: --rlds)" in result.output


def test_a_record_damaged_after_indexing_is_a_bad_episode_quarantined_or_failed(rlds, tiny_teacher, tmp_path):
    import os
    import shutil

    from featcache.runner import ExtractFailed

    folder = Path(shutil.copytree(rlds, tmp_path / "decayed"))
    open_source(SourceSpec(root=str(folder)))  # indexed while whole
    shard = sorted(folder.glob("*.tfrecord-*"))[0]
    stat = shard.stat()
    data = bytearray(shard.read_bytes())
    (first, _), (second, _) = list(iter_records(shard))
    data[second.offset + 10] ^= 0xFF  # inside episode 1's record
    shard.write_bytes(bytes(data))
    os.utime(shard, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # as a disk that decays under its files' metadata
    options = dict(frames_per_shard=4, progress=False)
    with pytest.raises(ExtractFailed, match="episode 1: the data's checksum does not match|the data's checksum"):
        extract(SourceSpec(root=str(folder)), tiny_teacher, ExtractOptions(out=str(tmp_path / "a.zarr"), **options))
    summary = extract(SourceSpec(root=str(folder)), tiny_teacher,
                      ExtractOptions(out=str(tmp_path / "b.zarr"), on_error="skip-episode", **options))  # fmt: skip
    assert summary.published and {q["episode"] for q in summary.quarantined} == {1}


def test_rlds_names_a_folder_that_must_be_rlds(rlds, sample_dataset, tmp_path):
    spec = SourceOptions(rlds=str(rlds), cameras=("image",)).resolve()
    assert (spec.root, spec.format) == (str(rlds), "rlds") and isinstance(open_source(spec), RLDSSource)
    for args, message in (
        (["--rlds", str(sample_dataset)], f"{sample_dataset.resolve()} is not an RLDS folder"),
        (["--rlds", str(rlds), "--root", str(rlds)], "give one of --rlds DIR, --root DIR and --repo-id ID"),
    ):
        result = CliRunner().invoke(main, ["extract", *args, "--teacher", "vggt-tiny", "--random-init",
                                           "--out", str(tmp_path / "s.zarr")])  # fmt: skip
        assert result.exit_code == 2 and message in result.output, result.output
        assert not (tmp_path / "s.zarr").exists()


@pytest.mark.parametrize("target_dtype", ["float16", "int8"])
def test_a_shard_added_grows_the_store_as_lerobot_growth_does(tiny_teacher, tmp_path, target_dtype):
    folder = tmp_path / "grows" / "1.0.0"
    options = dict(frames_per_shard=4, progress=False, target_dtype=target_dtype)
    write_rlds_dataset(folder, [[5, 3]])
    store = tmp_path / "s.zarr"
    extract(SourceSpec(root=str(folder)), tiny_teacher, ExtractOptions(out=str(store), **options))
    # TFDS names shards "-of-N": the new shard renames the old one, whose bytes stay what the store read.
    old = folder / "sample_rlds-train.tfrecord-00000-of-00001"
    write_rlds_dataset(folder, [[5, 3], [7]])
    assert (folder / "sample_rlds-train.tfrecord-00000-of-00002").read_bytes() == old.read_bytes()
    old.unlink()
    summary = extract(SourceSpec(root=str(folder)), tiny_teacher, ExtractOptions(out=str(store), **options))
    assert summary.grew_from_frames == 8
    fresh = extract(SourceSpec(root=str(folder)), tiny_teacher,
                    ExtractOptions(out=str(tmp_path / "fresh.zarr"), **options))  # fmt: skip
    grown, whole = open_store(store), open_store(fresh.store)
    assert grown.provenance.dataset.num_episodes == 3
    assert grown.provenance.dataset.fingerprint == whole.provenance.dataset.fingerprint
    for camera in ("image", "wrist_image"):  # an int8 array keeps its quantiser: the same bytes as a fresh one
        assert np.array_equal(grown.targets(camera, range(15)), whole.targets(camera, range(15)))
    # An old shard rewritten with other frames is a change, not growth: refused, naming its episodes.
    write_rlds_dataset(folder, [[5, 3], [7]], frame_of=lambda episode, frame, camera: 255 - v2_frame(episode, frame, (48, 64)))  # fmt: skip
    with pytest.raises(FeatcacheError, match=r"its first 3 episodes are no longer those"):
        extract(SourceSpec(root=str(folder)), tiny_teacher, ExtractOptions(out=str(store), **options))


def test_pretraining_on_an_rlds_folder_end_to_end(rlds, tmp_path):
    from glad_train.cli import main as train

    store = tmp_path / "s.zarr"
    common = ["--rlds", str(rlds), "--camera", "image", "--random-init", "--out", str(store)]
    for args in (["--teacher", "vggt-tiny", "--grid", "16x16"], ["--teacher", "univla-lam-tiny", "--lam-window", "3"]):
        result = CliRunner().invoke(main, ["extract", *common, *args], catch_exceptions=False)
        assert result.exit_code == 0, result.output
    result = CliRunner().invoke(train, ["pretrain", "--cache", str(store), "--out", str(tmp_path / "run"),
                                        "--steps", "2", "--batch-size", "2", "--actions", "latent", "--no-progress"],
                                catch_exceptions=False)  # fmt: skip
    assert result.exit_code == 0, result.output
    metrics = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in metrics if "loss" in m] == [1, 2]
    assert all(np.isfinite(m["loss"]) for m in metrics if "loss" in m)
