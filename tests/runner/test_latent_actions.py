"""Latent actions cached beside the features: UniVLA's frame pairing, codes equal to the model's own, and every
guarantee of the store (resume, growth, rebuild, verify) for both teachers in one store, neither touching the other."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from featcache.cli import main
from featcache.errors import DatasetChangedError, MissingArrayError, TeacherError
from featcache.runner import ExtractOptions, extract
from featcache.sample import append_sample_episodes, write_sample_dataset
from featcache.sources import SourceSpec, open_source
from featcache.sources.base import DatasetInfo, Episode
from featcache.store import open_store
from featcache.teachers.lam import LAMConfig
from featcache.teachers.lam.spec import FramePairs, LAMSpec, frame_pairs
from featcache.teachers.registry import resolve_teacher
from tests.helpers import stop_after

TOP, WRIST = "observation.images.top", "observation.images.wrist"
def lam(config_file: Path, window: int = 3) -> LAMSpec:
    return resolve_teacher("univla-lam", config=config_file, random_init=True, seed=2, lam_window=window)


def run(dataset: Path, teacher, out: Path, **options):
    return extract(SourceSpec(root=str(dataset)), teacher, ExtractOptions(out=str(out), frames_per_shard=4,
                                                                          progress=False, **options))  # fmt: skip


def shard_files(store: Path, array: str) -> dict[str, bytes]:
    return {str(p.relative_to(store)): p.read_bytes() for p in sorted(store.glob(f"*/{array}/c/**/*")) if p.is_file()}


class IndexFrames:
    """A source whose every frame is one grey level: its global index."""

    def __init__(self, lengths: list[int]) -> None:
        starts = np.cumsum([0] + lengths[:-1])
        episodes = tuple(Episode(i, int(s), n) for i, (s, n) in enumerate(zip(starts, lengths, strict=True)))
        self.info = DatasetInfo("local/x", "/x", None, "v3.0", 10.0, ("cam",), {"cam": "video"}, episodes, "h")

    def frames(self, camera: str, episode: Episode, first: int, stop: int) -> np.ndarray:
        values = np.arange(episode.start + first, episode.start + stop, dtype=np.uint8)
        return np.broadcast_to(values[:, None, None, None], (stop - first, 32, 40, 3)).copy()


def paired_indices(pairs: FramePairs) -> np.ndarray:
    """The global index each pair's two frames show."""
    return pairs.frames[pairs.pairs][..., 0, 0, 0].astype(int)


def test_frame_t_pairs_with_t_plus_k_clamped_to_its_episodes_last_frame():
    source = IndexFrames([5, 3, 7])  # global frames 0-4, 5-7, 8-14
    # Rows 3..9 cross both episode ends, as a shard of 4 starting at frame 3 and the next one would.
    pairs = frame_pairs(source, "cam", 3, 10, window=3)
    np.testing.assert_array_equal(paired_indices(pairs), [[3, 4], [4, 4], [5, 7], [6, 7], [7, 7], [8, 10], [9, 11]])
    assert pairs.frames.shape[1:] == (224, 224, 3)
    assert len(pairs.frames) == 2 + 3 + 4  # each frame decoded once per run: 3-4, 5-7, 8-11
    one = frame_pairs(source, "cam", 0, 15, window=1)
    np.testing.assert_array_equal(paired_indices(one), np.repeat(np.arange(15)[:, None], 2, axis=1))


def test_shared_dino_features_give_the_codes_of_each_pair_run_alone(lam_config_file):
    spec = lam(lam_config_file)
    model = spec.build("cpu")
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (4, 224, 224, 3), dtype=np.uint8)
    pairs = FramePairs(frames, np.array([[0, 2], [1, 3], [2, 3], [3, 3]]))
    shared = spec.compute(model, pairs, 3, np.arange(4), "cam")
    videos = torch.from_numpy(frames[pairs.pairs]).permute(0, 1, 4, 2, 3).float() / 255
    alone = model.vq_encode(videos).indices
    assert shared.dtype == np.uint8 and shared.shape == (4, 4)
    np.testing.assert_array_equal(shared, alone.numpy())


def test_codes_equal_univlas_own_on_the_reference(reference_dir):
    tiny = reference_dir / "lam_tiny_ref_a"
    config = LAMConfig.from_dict(json.loads((tiny / "lam_tiny_ref_a.json").read_text())["config"])
    from safetensors.torch import load_file

    from featcache.teachers.common.checkpoints import file_sha256

    weights = tiny / "lam_tiny_ref_a.ckpt"
    spec = LAMSpec("lam-custom", config, weights=str(weights), weights_sha256=file_sha256(weights))
    io = load_file(tiny / "lam_tiny_ref_a.io.safetensors")
    frames = io["frames_uint8"].permute(0, 1, 3, 4, 2).reshape(-1, 224, 224, 3).numpy()
    codes = spec.compute(spec.build("cpu"), FramePairs(frames, np.arange(6).reshape(3, 2)), 4, np.arange(3), "cam")
    np.testing.assert_array_equal(codes, io["indices"].numpy())


@pytest.fixture(scope="module")
def both_store(sample_dataset, tiny_teacher, lam_config_file, tmp_path_factory) -> Path:
    """The sample dataset's features, then its latent actions, in one store."""
    out = tmp_path_factory.mktemp("both") / "s.zarr"
    run(sample_dataset, tiny_teacher, out)
    run(sample_dataset, lam(lam_config_file), out)
    return out


def test_latent_actions_are_stored_beside_the_features_without_touching_them(
    sample_dataset, tiny_teacher, lam_config_file, tmp_path
):
    out = tmp_path / "s.zarr"
    run(sample_dataset, tiny_teacher, out)
    features = shard_files(out, "features")
    summary = run(sample_dataset, lam(lam_config_file), out)
    assert summary.complete and summary.published and summary.frames == 2 * 19
    assert shard_files(out, "features") == features
    assert open_store(out).is_complete and open_store(out).provenance.teacher.name == "vggt-tiny"
    codes = open_store(out, array="latent_actions")
    assert codes.is_complete and codes.layout.row_shape == (4,) and codes.layout.dtype == "uint8"
    teacher = codes.provenance.teacher
    assert (teacher.name, teacher.params["window"], teacher.real_teacher) == ("lam-custom", 3, False)
    assert "grid" not in teacher.params and "layer" not in teacher.params


def test_stored_codes_are_the_models_codes_of_univlas_pairs(both_store, sample_dataset, lam_config_file):
    spec = lam(lam_config_file)
    model = spec.build("cpu")
    source = open_source(SourceSpec(root=str(sample_dataset)))
    expected = spec.compute(model, frame_pairs(source, TOP, 0, 19, 3), 8, np.arange(19), TOP)
    np.testing.assert_array_equal(open_store(both_store, array="latent_actions").targets(TOP, np.arange(19)), expected)


def test_verify_and_inspect_cover_both_arrays(both_store):
    result = CliRunner().invoke(main, ["verify", str(both_store), "--recompute", "3"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["ok"] and sorted(report["arrays"]) == ["features", "latent_actions"]
    assert report["arrays"]["latent_actions"]["recomputed"] == 3
    assert report["arrays"]["latent_actions"]["recompute_max_error"] == 0.0
    inspected = json.loads(CliRunner().invoke(main, ["inspect", str(both_store), "--array", "latent_actions",
                                                     "--json"]).output)
    refused = CliRunner().invoke(main, ["inspect", str(both_store), "--array", "latent_actions", "--png", "p.png"])
    assert refused.exit_code == 2 and "--array latent_actions has no picture" in refused.output
    assert list(inspected["arrays"]) == ["latent_actions"]
    assert inspected["arrays"]["latent_actions"]["status"]["complete"] is True


def test_a_store_without_latent_actions_says_how_to_make_them(tmp_path, sample_dataset, tiny_teacher):
    out = tmp_path / "s.zarr"
    run(sample_dataset, tiny_teacher, out)
    with pytest.raises(MissingArrayError, match="holds no latent_actions array .*--teacher univla-lam"):
        open_store(out, array="latent_actions")


def test_a_killed_lam_run_resumes_byte_identical(both_store, sample_dataset, tiny_teacher, lam_config_file, tmp_path,
                                                 monkeypatch):  # fmt: skip
    out = tmp_path / "s.zarr"
    run(sample_dataset, tiny_teacher, out)
    stop_after(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        run(sample_dataset, lam(lam_config_file), out, threads_per_worker=1)
    monkeypatch.undo()
    partial = open_store(out, array="latent_actions")
    assert 0 < partial.completeness().shards_done < 10 and partial.published is None
    summary = run(sample_dataset, lam(lam_config_file), out)
    assert summary.shards_skipped == 3 and summary.published
    assert shard_files(out, "latent_actions") == shard_files(both_store, "latent_actions")
    assert shard_files(out, "features") == shard_files(both_store, "features")


def test_both_arrays_grow_each_on_its_own_run(tiny_teacher, lam_config_file, tmp_path):
    dataset = write_sample_dataset(tmp_path / "ds", lengths=[5, 3], image_size=(48, 64),
                                   cameras={TOP: "video", WRIST: "image"})  # fmt: skip
    out = tmp_path / "s.zarr"
    run(dataset, tiny_teacher, out)
    run(dataset, lam(lam_config_file), out)
    old_codes = open_store(out, array="latent_actions").targets(TOP, np.arange(8))
    append_sample_episodes(dataset, [6], seed=5)
    grown = run(dataset, lam(lam_config_file), out)
    assert grown.grew_from_frames == 8 and grown.published
    codes = open_store(out, array="latent_actions")
    assert codes.num_frames == 14
    np.testing.assert_array_equal(codes.targets(TOP, np.arange(8)), old_codes)  # pairs never cross episodes
    features = open_store(out)
    assert features.num_frames == 8 and features.layout.num_frames == 8  # untouched until its own run
    run(dataset, tiny_teacher, out)
    assert open_store(out).num_frames == 14
    assert CliRunner().invoke(main, ["verify", str(out)]).exit_code == 0


def test_rebuilding_the_latent_actions_keeps_the_features(both_store, sample_dataset, lam_config_file, tmp_path):
    out = Path(shutil.copytree(both_store, tmp_path / "s.zarr"))
    features = shard_files(out, "features")
    inode = next(out.glob("*/features/c/0/0/0")).stat().st_ino
    with pytest.raises(Exception, match="teacher.window: store has 3, asked for 5"):
        run(sample_dataset, lam(lam_config_file, window=5), out)
    summary = run(sample_dataset, lam(lam_config_file, window=5), out, overwrite=True)
    assert summary.published and summary.written_to == str(out)
    assert open_store(out, array="latent_actions").provenance.teacher.params["window"] == 5
    assert shard_files(out, "features") == features and open_store(out).is_complete
    assert next(out.glob("*/features/c/0/0/0")).stat().st_ino == inode  # carried over, not rewritten
    assert CliRunner().invoke(main, ["verify", str(out)]).exit_code == 0


@pytest.mark.parametrize("overwrite", [False, True])
def test_a_store_holds_one_dataset(sample_dataset, tiny_teacher, lam_config_file, tmp_path, overwrite):
    other = write_sample_dataset(tmp_path / "other", lengths=[5, 3, 7, 4], image_size=(64, 80), seed=9,
                                 cameras={TOP: "video", WRIST: "image"})  # fmt: skip
    out = tmp_path / "s.zarr"
    run(sample_dataset, tiny_teacher, out)
    with pytest.raises(DatasetChangedError, match="is not the one the features array of store .* was made from"):
        run(other, lam(lam_config_file), out, overwrite=overwrite)
    assert open_store(out).is_complete


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--teacher", "univla-lam", "--random-init", "--grid", "8x8"], "--grid apply to VGGT teachers"),
        (["--teacher", "univla-lam", "--random-init", "--lam-window", "0"], "--lam-window must be >= 1"),
        (["--teacher", "vggt-tiny", "--random-init", "--lam-window", "3"], "--lam-window applies to the latent"),
        (["--teacher", "univla-lam"], "give --teacher-weights lam-stage-2.ckpt"),
    ],
)
def test_bad_lam_options_fail_in_one_line_with_exit_2(sample_dataset, tmp_path, args, message):
    result = CliRunner().invoke(main, ["extract", "--root", str(sample_dataset), "--out", str(tmp_path / "s.zarr"),
                                       *args])  # fmt: skip
    assert result.exit_code == 2 and message in result.output, result.output
    assert not (tmp_path / "s.zarr").exists()


def test_a_lam_checkpoint_that_does_not_fit_is_refused_by_name(reference_dir, tmp_path):
    with pytest.raises(TeacherError, match="does not fit the LAM config"):
        resolve_teacher("univla-lam", weights=str(reference_dir / "lam_tiny_ref_a" / "lam_tiny_ref_a.ckpt"))


def test_a_job_spec_keeps_the_latent_actions_current(both_store, sample_dataset, lam_config_file, tmp_path):
    from featcache.jobs import load_job_spec, run_job

    out = Path(shutil.copytree(both_store, tmp_path / "s.zarr"))
    spec = tmp_path / "lam.toml"
    spec.write_text(
        f'[source]\nroot = "{sample_dataset}"\n[teacher]\nname = "univla-lam"\nconfig = "{lam_config_file}"\n'
        f'random_init = true\nseed = 2\nlam_window = 3\n[store]\npath = "{out}"\nframes_per_shard = 4\n'
        '[verify]\nlevel = "recompute"\nrecompute = 2\n'
    )
    features = shard_files(out, "features")
    first = run_job(load_job_spec(spec))
    assert first.status == "updated" and first.verify["array"] == "latent_actions" and first.verify["ok"]
    assert run_job(load_job_spec(spec)).status == "up-to-date"
    assert shard_files(out, "features") == features
    spec.write_text(spec.read_text().replace("lam_window = 3", "lam_window = 4"))
    with pytest.raises(Exception, match="teacher.window: store has 3, asked for 4"):
        run_job(load_job_spec(spec))


def test_an_undecodable_episode_is_quarantined_in_the_latent_actions(sample_dataset, lam_config_file, tmp_path):
    from featcache.errors import MissingRowsError
    from tests.reliability.test_bad_input import corrupt_images_of_episode

    dataset = Path(shutil.copytree(sample_dataset, tmp_path / "ds"))
    corrupt_images_of_episode(dataset, episode=2)  # wrist frames 8..14
    out = tmp_path / "s.zarr"
    summary = run(dataset, lam(lam_config_file), out, on_error="skip-episode")
    assert summary.published and [(q["camera"], q["episode"]) for q in summary.quarantined] == [(WRIST, 2)]
    codes = open_store(out, array="latent_actions")
    with pytest.raises(MissingRowsError, match="episode 2 is quarantined"):
        codes.targets(WRIST, [9])
    assert codes.targets(WRIST, [7, 15]).max() < 16 and codes.targets(TOP, [9]).max() < 16
    assert CliRunner().invoke(main, ["verify", str(out)]).exit_code == 0


def test_rebuilding_codes_of_one_camera_keeps_the_features_of_every_camera(sample_dataset, tiny_teacher,
                                                                           lam_config_file, tmp_path):  # fmt: skip
    out = tmp_path / "s.zarr"
    run(sample_dataset, tiny_teacher, out)
    one_camera = SourceSpec(root=str(sample_dataset), cameras=(TOP,))
    options = ExtractOptions(out=str(out), frames_per_shard=4, progress=False)
    extract(one_camera, lam(lam_config_file), options)
    before = open_store(out).targets(WRIST, np.arange(19))
    rebuilt = extract(one_camera, lam(lam_config_file, window=4), ExtractOptions(**(vars(options) | {"overwrite": True})))
    assert rebuilt.published and open_store(out, array="latent_actions").cameras == (TOP,)
    np.testing.assert_array_equal(open_store(out).targets(WRIST, np.arange(19)), before)
    np.testing.assert_array_equal(open_store(out).episode_index(WRIST), [0] * 5 + [1] * 3 + [2] * 7 + [3] * 4)
    import zarr

    assert sorted(zarr.open_group(out, mode="r")[WRIST].array_keys()) == ["episode_index", "features", "frame_index"]
    assert CliRunner().invoke(main, ["verify", str(out)]).exit_code == 0


def test_a_dask_worker_makes_the_same_codes(both_store, sample_dataset, lam_config_file, tmp_path):
    out = tmp_path / "s.zarr"
    summary = run(sample_dataset, lam(lam_config_file), out, workers=1)
    assert summary.complete and summary.shards_done == 10
    assert shard_files(out, "latent_actions") == shard_files(both_store, "latent_actions")


def test_a_lam_config_file_reads_as_a_vggt_one(reference_dir, tmp_path):
    wrapped = reference_dir / "lam_tiny_ref_a" / "lam_tiny_ref_a.json"  # {"config": {...}, ...}
    spec = resolve_teacher("univla-lam", config=wrapped, random_init=True)
    assert spec.config == LAMConfig.from_dict(json.loads(wrapped.read_text())["config"]) and spec.name == "lam-custom"
    with pytest.raises(TeacherError, match="teacher config not found: .*nope.json"):
        resolve_teacher("univla-lam", config=tmp_path / "nope.json", random_init=True)
