"""``featcache extract --repo-id`` / ``--dataset``: the dataset comes through lerobot's own code into lerobot's cache,
once; ``--revision`` pins a commit, which the store records; offline, a filled cache is enough, and an empty one gets
a line saying what to download, which works."""

from __future__ import annotations

import shlex
from pathlib import Path

import numpy as np

from featcache.sources import SourceSpec, open_source
from featcache.store import open_store
from tests.hub.helpers import CAMERA, DATASET, WEIGHTS, error_line, extract_args, featcache
from tests.hub.server import folder_files


def _snapshot(tmp_path, repo_id: str, sha: str):
    return tmp_path / "home" / "lerobot" / "hub" / f"datasets--{repo_id.replace('/', '--')}" / "snapshots" / sha


def _features(store_path) -> np.ndarray:
    return open_store(store_path).features(CAMERA)[:]


def test_repo_id_downloads_into_lerobots_cache_once(hub, repos, release, checkpoint, tmp_path):
    result = featcache(*extract_args(tmp_path / "first.zarr"))
    assert result.exit_code == 0, result.output
    assert sorted(hub.downloads(DATASET)) == sorted(release.files)  # every file, each once
    assert hub.downloads(WEIGHTS) == ["model.safetensors"]
    # The commit is listed once: the metadata download and the full one share huggingface_hub's cached listing.
    assert [r.route for r in hub.requests].count("tree") == 1
    snapshot = _snapshot(tmp_path, DATASET, repos[DATASET])
    assert folder_files(snapshot) == release.files
    dataset = open_store(tmp_path / "first.zarr").provenance.dataset
    assert (dataset.repo_id, dataset.revision, dataset.root) == (DATASET, repos[DATASET], str(snapshot))
    assert dataset.num_frames == release.num_frames

    local = featcache(*extract_args(tmp_path / "local.zarr", "--root", str(release.root), weights=str(checkpoint)))
    assert local.exit_code == 0, local.output
    np.testing.assert_array_equal(_features(tmp_path / "first.zarr"), _features(tmp_path / "local.zarr"))

    hub.requests.clear()
    again = featcache(*extract_args(tmp_path / "second.zarr"))
    assert again.exit_code == 0, again.output
    assert hub.downloads() == []
    # What is left is naming the commit: the dataset's tag and the weights' branch.
    assert hub.routes() <= {"refs", "revision", "resolve"}
    assert {r.method for r in hub.requests if r.route == "resolve"} == {"HEAD"}
    np.testing.assert_array_equal(_features(tmp_path / "second.zarr"), _features(tmp_path / "first.zarr"))


def test_dataset_preset_fetches_its_repo(hub, repos, release, tmp_path):
    # The libero preset as shipped (featcache/datasets.toml), served by the test hub under its real repo id.
    sha = hub.publish("dataset", "HuggingFaceVLA/libero", release.files, tags=("v3.0",))
    result = featcache(*extract_args(tmp_path / "libero.zarr", "--dataset", "libero"))
    assert result.exit_code == 0, result.output
    provenance = open_store(tmp_path / "libero.zarr").provenance
    assert (provenance.dataset.repo_id, provenance.dataset.revision) == ("HuggingFaceVLA/libero", sha)
    assert provenance.layout.cameras == (CAMERA,)
    assert sorted(hub.downloads("HuggingFaceVLA/libero")) == sorted(release.files)


def test_revision_pins_the_commit_and_the_store_records_it(hub, repos, newer_release, tmp_path):
    tagged = repos[DATASET]
    newer = hub.publish("dataset", DATASET, newer_release.files)  # main moves on; the v3.0 tag stays
    assert newer != tagged

    # No --revision: lerobot's choice, the v3.0 tag.
    assert open_source(SourceSpec(repo_id=DATASET)).info.revision == tagged
    assert open_source(SourceSpec(repo_id=DATASET, revision=tagged)).info.revision == tagged

    result = featcache(*extract_args(tmp_path / "main.zarr", "--repo-id", DATASET, "--revision", "main"))
    assert result.exit_code == 0, result.output
    dataset = open_store(tmp_path / "main.zarr").provenance.dataset
    assert (dataset.revision, dataset.num_frames) == (newer, newer_release.num_frames)
    assert folder_files(_snapshot(tmp_path, DATASET, newer)) == newer_release.files
    # The names resolved are cached with their commits: what lets an offline run find them.
    refs = _snapshot(tmp_path, DATASET, newer).parent.parent / "refs"
    assert (refs / "main").read_text() == newer and (refs / "v3.0").read_text() == tagged


def _extracts_asking_the_hub_nothing(hub, repos, out: Path) -> None:
    """An extract to ``out`` succeeds with no request to the hub, from the dataset's pinned commit."""
    hub.requests.clear()
    result = featcache(*extract_args(out))
    assert result.exit_code == 0, result.output
    assert hub.requests == []
    assert open_store(out).provenance.dataset.revision == repos[DATASET]


def test_offline_with_the_cache_filled_needs_no_hub(hub, repos, offline, tmp_path):
    assert featcache(*extract_args(tmp_path / "online.zarr")).exit_code == 0
    offline()
    _extracts_asking_the_hub_nothing(hub, repos, tmp_path / "offline.zarr")
    np.testing.assert_array_equal(_features(tmp_path / "offline.zarr"), _features(tmp_path / "online.zarr"))


def _run_hf(command: str) -> None:
    """Run the ``hf download …`` command an error line offers, as the user would (in this process, so that the
    guard and the test hub apply)."""
    from huggingface_hub.cli.hf import app

    words = shlex.split(command)
    assert words[:2] == ["hf", "download"], command
    app(words[1:], standalone_mode=False)


def _offered_command(line: str) -> str:
    assert line.count("`") == 2, line
    return line.split("`")[1]


def test_offline_with_an_empty_cache_says_what_to_download(hub, repos, offline, tmp_path):
    offline()
    weights_missing = error_line(failed := featcache(*extract_args(tmp_path / "s.zarr")))
    assert failed.exit_code == 2
    assert WEIGHTS in weights_missing and "HF_HUB_OFFLINE" in weights_missing
    assert _offered_command(weights_missing) == f"hf download {WEIGHTS} model.safetensors"

    offline(False)
    _run_hf(_offered_command(weights_missing))
    offline()
    dataset_missing = error_line(failed := featcache(*extract_args(tmp_path / "s.zarr")))
    assert failed.exit_code == 2
    lerobot_hub = tmp_path / "home" / "lerobot" / "hub"
    expected = f"hf download {DATASET} --repo-type dataset --revision v3.0 --cache-dir {lerobot_hub}"
    assert _offered_command(dataset_missing) == expected

    offline(False)
    _run_hf(_offered_command(dataset_missing))
    offline()
    _extracts_asking_the_hub_nothing(hub, repos, tmp_path / "s.zarr")


def test_a_v2_repo_is_pinned_to_its_tag_and_only_the_chosen_cameras_videos_are_fetched(hub, repos, checkpoint,
                                                                                        tmp_path):  # fmt: skip
    from tests.helpers import write_v2_dataset

    cameras = {CAMERA: "video", "observation.images.wrist": "video"}
    root = write_v2_dataset(tmp_path / "legacy", "v2.1", [3, 2], cameras)
    files = folder_files(root)
    sha = hub.publish("dataset", "lab/legacy", files, tags=("v2.1",))
    result = featcache(*extract_args(tmp_path / "s.zarr", "--repo-id", "lab/legacy", "--camera", CAMERA))
    assert result.exit_code == 0, result.output
    fetched = set(hub.downloads("lab/legacy"))
    assert fetched == {name for name in files if "observation.images.wrist" not in name}
    assert {n for n in files if n.startswith("videos/")} - fetched == {
        "videos/chunk-000/observation.images.wrist/episode_000000.mp4",
        "videos/chunk-000/observation.images.wrist/episode_000001.mp4"}
    dataset = open_store(tmp_path / "s.zarr").provenance.dataset
    assert (dataset.repo_id, dataset.revision, dataset.codebase_version) == ("lab/legacy", sha, "v2.1")
    # glad-train opens the snapshot as a folder, without the other camera's videos.
    assert open_source(SourceSpec(root=dataset.root, cameras=(CAMERA,))).info.num_frames == 5
    local = featcache(*extract_args(tmp_path / "local.zarr", "--root", str(root), "--camera", CAMERA,
                                    weights=str(checkpoint)))  # fmt: skip
    assert local.exit_code == 0, local.output
    assert np.array_equal(_features(tmp_path / "s.zarr"), _features(tmp_path / "local.zarr"))
