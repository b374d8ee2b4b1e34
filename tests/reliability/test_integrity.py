"""The store's promise across growth, moves and bad options: never a fill row, exit codes as documented."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from featcache.cli import main
from featcache.errors import MissingRowsError
from featcache.sample import append_sample_episodes, write_sample_dataset
from featcache.store import QuarantineEntry, open_store
from tests.reliability.conftest import TOP, WRIST
from tests.reliability.test_bad_input import corrupt_images_of_episode, extract_cli


def invoke(*args: str):
    return CliRunner().invoke(main, list(args), catch_exceptions=False)


@pytest.fixture
def short_last_episode(tmp_path) -> Path:
    """Episodes of 4, 4, 4 and 2 frames: with shards of 4, episode 3 lies wholly in the last, partial shard."""
    return write_sample_dataset(tmp_path / "ds", lengths=[4, 4, 4, 2], image_size=(48, 64),
                                cameras={TOP: "video", WRIST: "image"})  # fmt: skip


def test_a_quarantined_episode_stays_quarantined_when_the_store_grows(short_last_episode, tmp_path):
    corrupt_images_of_episode(short_last_episode, episode=3)
    out = tmp_path / "s.zarr"
    assert extract_cli(short_last_episode, out, "--on-error", "skip-episode").exit_code == 0
    append_sample_episodes(short_last_episode, [3], seed=8)
    grown = extract_cli(short_last_episode, out, "--on-error", "skip-episode")
    assert grown.exit_code == 0, grown.output
    store = open_store(out)
    assert store.num_frames == 17 and store.quarantine == (QuarantineEntry(WRIST, 3, store.quarantine[0].error),)
    assert [q["episode"] for q in store.book.record(WRIST, 3).quarantined] == [3]  # the grown shard's record says so too
    with pytest.raises(MissingRowsError, match="episode 3 is quarantined"):
        store.targets(WRIST, [12])
    assert np.isfinite(store.targets(WRIST, [11, 14, 16]).astype(np.float32)).all()
    verified = invoke("verify", str(out))
    assert verified.exit_code == 0, verified.output


def test_inspect_draws_a_store_that_is_not_published_yet(sample_dataset, tmp_path, monkeypatch):
    from tests.reliability.conftest import partial_store

    out = partial_store(monkeypatch, Path(shutil.copytree(sample_dataset, tmp_path / "ds")), _tiny(), tmp_path / "s.zarr")
    png = tmp_path / "preview.png"
    result = invoke("inspect", str(out), "--png", str(png), "--frames", "2")
    assert result.exit_code == 0, result.output
    assert png.stat().st_size > 0
    zero = invoke("inspect", str(out), "--png", str(png), "--frames", "0")
    assert zero.exit_code == 2 and "0 is not in the range x>=1" in zero.output


def _tiny():
    from featcache.teachers.registry import resolve_teacher

    return resolve_teacher("vggt-tiny", random_init=True, seed=1, grid=(4, 4))


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--frames-per-shard", "0"], "--frames-per-shard must be >= 1, got 0"),
        (["--batch-size", "0"], "--batch-size must be >= 1, got 0"),
    ],
)
def test_bad_options_exit_2(sample_dataset, tmp_path, args, fragment):
    result = extract_cli(sample_dataset, tmp_path / "s.zarr", *args)
    assert result.exit_code == 2 and fragment in result.output
    assert not (tmp_path / "s.zarr").exists()


def test_an_out_that_is_not_a_store_exits_2_and_is_kept(sample_dataset, tmp_path):
    folder = tmp_path / "precious"
    folder.mkdir()
    (folder / "notes.txt").write_text("keep")
    result = extract_cli(sample_dataset, folder)
    assert result.exit_code == 2 and "is not a featcache store" in result.output
    assert (folder / "notes.txt").read_text() == "keep"


def test_sample_dataset_refuses_no_episodes(tmp_path):
    for count in ("0", "-1"):
        result = invoke("sample-dataset", str(tmp_path / "ds"), "--episodes", count)
        assert result.exit_code == 2 and f"--episodes must be >= 1, got {count}" in result.output


def test_verify_recompute_finds_a_dataset_that_moved(sample_dataset, tmp_path):
    dataset = Path(shutil.copytree(sample_dataset, tmp_path / "ds"))
    out = tmp_path / "s.zarr"
    assert extract_cli(dataset, out).exit_code == 0
    moved = dataset.rename(tmp_path / "moved")
    lost = CliRunner().invoke(main, ["verify", str(out), "--recompute", "2"])
    assert lost.exit_code == 2 and "dataset folder not found" in lost.output
    found = invoke("verify", str(out), "--recompute", "2", "--root", str(moved))
    assert found.exit_code == 0 and json.loads(found.stdout)["arrays"]["features"]["recomputed"] == 2


def test_a_run_reports_bad_input_as_its_status(tmp_path, monkeypatch):
    spec = tmp_path / "job.toml"
    spec.write_text(f'[source]\nroot = "{tmp_path}/missing"\n[teacher]\nname = "vggt-tiny"\nrandom_init = true\n'
                    f'[store]\npath = "{tmp_path}/s.zarr"\n')  # fmt: skip
    result = CliRunner().invoke(main, ["run", str(spec)])
    assert result.exit_code == 2 and '"status": "bad-input"' in result.output


def test_a_grid_finer_than_the_teachers_patches_is_refused(sample_dataset, tmp_path):
    result = CliRunner().invoke(main, [
        "extract", "--root", str(sample_dataset), "--teacher", "vggt-tiny", "--random-init", "--grid", "40x40",
        "--out", str(tmp_path / "s.zarr"),
    ])  # fmt: skip
    assert result.exit_code == 2 and "--grid 40x40 is larger than the teacher's patch grid 30x37" in result.output  # 64x80 frames: a 420x518 crop
    assert not (tmp_path / "s.zarr").exists()


def test_a_store_with_damaged_provenance_is_refused_then_replaced_by_overwrite(dataset, tiny_teacher, tmp_path):
    from featcache.errors import DamagedStoreError
    from tests.reliability.conftest import run_extract

    out = tmp_path / "s.zarr"
    run_extract(dataset, tiny_teacher, out)
    metadata = out / "zarr.json"
    metadata.write_text(metadata.read_text().replace('"frames_per_shard": 4', '"frames_per_shard": 5'))
    with pytest.raises(DamagedStoreError, match="is damaged .*replace it with --overwrite"):
        run_extract(dataset, tiny_teacher, out)
    result = extract_cli(dataset, out)  # the command line: one line, exit 2
    assert len([line for line in result.output.splitlines() if line.startswith("Error:")]) == 1
    assert result.exit_code == 2 and "replace it with --overwrite" in result.output
    summary = run_extract(dataset, tiny_teacher, out, overwrite=True)
    assert summary.published and summary.complete and open_store(out).is_complete
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no rebuild or old copy left
