"""A store follows its dataset's content, not only its metadata: changed frames of an old episode are refused,
naming the episode, until a rebuild recomputes the store, every array of it."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from featcache.arrays import LATENT_ACTIONS
from featcache.errors import DatasetChangedError
from featcache.sources import SourceSpec, open_source
from featcache.store.layout import DATASET_FILES
from featcache.store import open_store
from featcache.teachers.registry import resolve_teacher
from glad_train.data.pairing import open_paired
from glad_train.errors import DataMismatchError
from tests.helpers import rename_task
from tests.reliability.conftest import TOP, WRIST, run_extract


def invert_images(root: Path, episode: int) -> Path:
    """Rewrite the PNG bytes of ``episode``'s wrist images inverted, in place, keeping every other byte of meaning."""
    path = root / open_source(SourceSpec(root=str(root))).info.episode_files[episode][WRIST].partition("#")[0]
    table = pq.read_table(path)
    images = table.column(WRIST).to_pylist()
    for row, episode_of_row in enumerate(table.column("episode_index").to_pylist()):
        if episode_of_row == episode:
            pixels = 255 - np.asarray(Image.open(io.BytesIO(images[row]["bytes"])))
            encoded = io.BytesIO()
            Image.fromarray(pixels).save(encoded, format="PNG")
            images[row] = {**images[row], "bytes": encoded.getvalue()}
    column = table.schema.get_field_index(WRIST)
    pq.write_table(table.set_column(column, table.schema.field(column), pa.array(images, table.schema.field(column).type)), path)
    return path


def test_changed_png_bytes_are_refused_naming_the_episode_and_recomputed_by_overwrite(dataset, tiny_teacher,
                                                                                     tmp_path):  # fmt: skip
    out = tmp_path / "s.zarr"
    run_extract(dataset, tiny_teacher, out)
    before = open_store(out).targets(WRIST, range(5, 8))
    record = json.loads(next(out.glob(f"{WRIST}/features/_records/*.json")).read_text())
    assert list(record["sources"]) == [f"data/chunk-000/file-000.parquet#{WRIST}"]
    invert_images(dataset, 1)
    with pytest.raises(DatasetChangedError) as refused:
        run_extract(dataset, tiny_teacher, out)
    message = str(refused.value)
    assert f"episodes 0, 1, 2, 3 (data/chunk-000/file-000.parquet#{WRIST}: sha256" in message
    assert "--overwrite" in message
    assert "\n" not in message
    with pytest.raises(DataMismatchError, match="the content of episodes 0, 1, 2, 3 .* changed since store"):
        open_paired(str(out), str(dataset), WRIST)  # glad-train never pairs the new images with the old targets
    rebuilt = run_extract(dataset, tiny_teacher, out, overwrite=True)
    assert rebuilt.published and rebuilt.frames == rebuilt.frames_total  # every frame, both cameras
    assert not np.array_equal(open_store(out).targets(WRIST, range(5, 8)), before)
    assert run_extract(dataset, tiny_teacher, out).shards_done == 0
    open_paired(str(out), str(dataset), WRIST)


def test_a_touched_file_is_hashed_once_and_a_changed_video_is_named(dataset, tiny_teacher, tmp_path):
    out = tmp_path / "s.zarr"
    run_extract(dataset, tiny_teacher, out)
    info = open_source(SourceSpec(root=str(dataset))).info
    video = dataset / info.episode_files[0][TOP]
    os.utime(video, ns=(1, 1))  # the same bytes at another time: re-hashed once, then remembered
    assert run_extract(dataset, tiny_teacher, out).shards_done == 0
    assert json.loads((out / DATASET_FILES).read_text())[info.episode_files[0][TOP]][:2] == [video.stat().st_size, 1]
    data_file = dataset / info.episode_files[0][WRIST].partition("#")[0]
    table = pq.read_table(data_file)  # another column written into the data file: the images are the same
    pq.write_table(table.append_column("labels", pa.array(range(table.num_rows))), data_file)
    assert run_extract(dataset, tiny_teacher, out).shards_done == 0
    data = bytearray(video.read_bytes())
    data[len(data) // 2] ^= 0xFF
    video.write_bytes(bytes(data))
    with pytest.raises(DatasetChangedError, match=f"the content of episodes 0, 1, 2, 3 \\({info.episode_files[0][TOP]}"):
        run_extract(dataset, tiny_teacher, out)


@pytest.mark.parametrize("rebuilt_first", ["features", LATENT_ACTIONS])
def test_a_rebuild_of_either_array_rebuilds_every_array_of_a_changed_dataset(dataset, tiny_teacher, lam_config_file,
                                                                            tmp_path, rebuilt_first):  # fmt: skip
    lam = resolve_teacher("univla-lam", config=lam_config_file, random_init=True, seed=2, lam_window=3)
    teachers = {"features": tiny_teacher, LATENT_ACTIONS: lam}
    out = tmp_path / "s.zarr"
    for teacher in teachers.values():
        run_extract(dataset, teacher, out)
    rename_task(dataset, 1, "put the cube in the other bowl")
    for teacher in teachers.values():
        with pytest.raises(DatasetChangedError, match="its first 4 episodes are no longer those"):
            run_extract(dataset, teacher, out)
    summary = run_extract(dataset, teachers[rebuilt_first], out, overwrite=True)
    assert summary.published and summary.rebuilt_arrays == [a for a in teachers if a != rebuilt_first]
    fingerprint = open_source(SourceSpec(root=str(dataset))).info.fingerprint
    for array in teachers:
        store = open_store(out, array=array)
        assert store.is_complete and store.published.fingerprint == fingerprint
    assert all(run_extract(dataset, teacher, out).shards_done == 0 for teacher in teachers.values())


def test_a_video_edited_with_its_size_and_mtime_restored_is_found_by_verify_content(dataset, tiny_teacher, tmp_path):
    """extract's check trusts an unchanged size and mtime (docs/reliability.md says so); ``verify --content``
    re-hashes every recorded file and names the changed one and its episodes."""
    from click.testing import CliRunner

    from featcache.cli import main

    out = tmp_path / "s.zarr"
    run_extract(dataset, tiny_teacher, out)
    info = open_source(SourceSpec(root=str(dataset))).info
    video = dataset / info.episode_files[0][TOP]
    found = video.stat()
    data = bytearray(video.read_bytes())
    data[len(data) // 2] ^= 0xFF
    video.write_bytes(bytes(data))
    os.utime(video, ns=(found.st_atime_ns, found.st_mtime_ns))  # as cp -p or rsync -a of a same-size file leaves it
    assert run_extract(dataset, tiny_teacher, out).shards_done == 0  # unseen by the cheap check
    assert CliRunner().invoke(main, ["verify", str(out)]).exit_code == 0
    result = CliRunner().invoke(main, ["verify", str(out), "--content"])
    assert result.exit_code == 1 and json.loads(result.stdout)["ok"] is False, result.output
    assert f"the content of episodes 0, 1, 2, 3 ({info.episode_files[0][TOP]}: sha256" in result.stderr
