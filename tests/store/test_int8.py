"""int8 target arrays: the rotated per-token quantisation's error on Gaussian and outlier-heavy rows, the rotation
fixed by its seed, stores extracted and converted to int8 read back as float16 near the float16 store's, the
quantiser each shard was encoded with checked, mixed dtypes refused, conversion resumable and byte-stable."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from featcache.cli import main
from featcache.convert import convert_store
from featcache.errors import BadInputError, LockHeldError, StoreError
from featcache.quantise import ROTATION_SEED, Int8Quantiser, hadamard, per_token_dequantise, per_token_int8
from featcache.runner import ExtractOptions, extract
from featcache.sources import SourceSpec
from featcache.store import open_store
from tests.helpers import lock_held_elsewhere

TOP = "observation.images.top"
FIRST_SIGNS = [-1, -1, 1, 1, -1, 1, 1, 1, -1, 1, -1, -1, -1, 1, 1, 1]  # rotation_signs(0, 16), fixed


def _relative_l2(approx: np.ndarray, exact: np.ndarray) -> np.ndarray:
    return np.linalg.norm(approx - exact, axis=-1) / np.linalg.norm(exact, axis=-1)


def outlier_rows(rng: np.random.Generator, frames: int = 8, tokens: int = 64, dim: int = 2048) -> np.ndarray:
    """Gaussian rows with "massive" channels as trained ViTs have: a few fixed channels 10–100× the rest, nearly
    constant across inputs, and one token-dependent spike."""
    rows = rng.normal(size=(frames, tokens, dim)).astype(np.float32)
    for channel, size in ((3, 100.0), (700, 40.0), (1500, 10.0)):
        rows[..., channel] = size * (1 + 0.05 * rng.normal(size=(frames, tokens)))
    rows[:, 5, 42] += 60.0
    return rows


def test_rotated_int8_is_under_one_percent_where_plain_per_token_int8_is_not():
    rng = np.random.default_rng(0)
    gaussian = rng.normal(size=(8, 64, 2048)).astype(np.float32)
    heavy = outlier_rows(rng)
    for rows, plain_floor in ((gaussian, 0.0), (heavy, 0.05)):
        quantiser = Int8Quantiser.fit(rows[:2], ROTATION_SEED)  # fitted on the first "shard", as a store does
        rotated = _relative_l2(quantiser.decode(quantiser.encode(rows)).astype(np.float32), rows)
        plain = _relative_l2(per_token_dequantise(*per_token_int8(rows)), rows)
        assert rotated.mean() < 0.01 and rotated.max() < 0.013
        assert plain.mean() > plain_floor
    # The ordinary channels of an outlier-heavy row: plain int8 drowns them, the rotation does not.
    normal = np.setdiff1d(np.arange(2048), [3, 42, 700, 1500])
    quantiser = Int8Quantiser.fit(heavy[:2], ROTATION_SEED)
    rotated = quantiser.decode(quantiser.encode(heavy)).astype(np.float32)[..., normal]
    plain = per_token_dequantise(*per_token_int8(heavy))[..., normal]
    assert _relative_l2(rotated, heavy[..., normal]).mean() < 0.012
    assert _relative_l2(plain, heavy[..., normal]).mean() > 0.1


def test_the_rotation_is_orthogonal_and_fixed_by_its_seed():
    mean = np.zeros(256, dtype=np.float32)
    rotation = Int8Quantiser(mean, 7).rotate(np.eye(256, dtype=np.float32))
    assert np.allclose(rotation @ rotation.T, np.eye(256), atol=1e-5)
    assert np.array_equal(Int8Quantiser(mean, 7).signs, Int8Quantiser(mean, 7).signs)
    assert not np.array_equal(Int8Quantiser(mean, 7).signs, Int8Quantiser(mean, 8).signs)
    x = np.random.default_rng(1).normal(size=(3, 256)).astype(np.float32)
    assert np.allclose(Int8Quantiser(mean + 1, 7).unrotate(Int8Quantiser(mean + 1, 7).rotate(x)), x, atol=1e-5)
    sylvester = np.array([[1.0]])
    while len(sylvester) < 32:
        sylvester = np.block([[sylvester, sylvester], [sylvester, -sylvester]])
    assert np.allclose(hadamard(x[:, :32]), x[:, :32] @ sylvester, atol=1e-4)
    # A scale rounded to float16 never lets a code pass ±127; the fill value (-128) is never a code.
    codes, _ = per_token_int8(np.array([[1.0, -1.0, 0.5004]], dtype=np.float32) * 1234.567)
    assert codes.min() >= -127 and codes.max() <= 127


@pytest.fixture(scope="module")
def stores(sample_dataset, tiny_teacher, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("int8")
    out = {}
    for dtype in ("float16", "int8"):
        options = ExtractOptions(out=str(root / f"{dtype}.zarr"), frames_per_shard=4, target_dtype=dtype, progress=False)
        out[dtype] = Path(extract(SourceSpec(root=str(sample_dataset)), tiny_teacher, options).store)
    return out


def test_an_int8_store_serves_float16_rows_near_the_float16_stores_in_half_the_bytes(stores):
    half, int8 = open_store(stores["float16"]), open_store(stores["int8"])
    frames = range(half.num_frames)
    exact = half.targets(TOP, frames).astype(np.float32)
    served = int8.targets(TOP, frames)
    assert served.dtype == np.float16 and served.shape == exact.shape
    assert _relative_l2(served.astype(np.float32), exact).max() < 0.02
    stored = int8.targets(TOP, frames, encoded=True)
    assert stored.dtype == np.int8 and stored.shape == (*exact.shape[:-1], exact.shape[-1] + 2)
    codes, scales = int8.book.encoding_state(TOP).split(stored)
    assert codes.shape == exact.shape and scales.dtype == np.float16
    record = int8.book.record(TOP, 0)
    assert record.quantiser == int8.book.encoding_state(TOP).digest
    assert record.nbytes < 0.55 * half.book.record(TOP, 0).nbytes
    result = CliRunner().invoke(main, ["verify", str(stores["int8"]), "--recompute", "3"])
    assert result.exit_code == 0 and json.loads(result.stdout)["arrays"]["features"]["recompute_max_error"] == 0.0


def test_the_rotation_signs_are_stored_and_the_same_on_every_machine(stores):
    from featcache.quantise import rotation_signs

    data = json.loads((stores["int8"] / TOP / "features" / "_quantiser.json").read_text())
    quantiser = open_store(stores["int8"]).book.encoding_state(TOP)
    assert data["format"] == "featcache-int8-hadamard-1" and data["digest"] == quantiser.digest
    assert np.array_equal(quantiser.signs, rotation_signs(ROTATION_SEED, 128))
    # SHA-256 in counter mode, not a library's random stream: these are the signs on any machine, forever.
    assert rotation_signs(0, 16).tolist() == FIRST_SIGNS


def test_a_first_shard_of_quarantined_episodes_only_leaves_the_quantiser_to_the_next(sample_dataset, tiny_teacher,
                                                                                    monkeypatch, tmp_path):  # fmt: skip
    from featcache.errors import SourceError
    from featcache.sources import lerobot

    original = lerobot.LeRobotSource.frames

    def broken_first_episode(self, camera, episode, first, stop):
        if episode.index == 0:
            raise SourceError("episode 0: a broken frame")
        return original(self, camera, episode, first, stop)

    monkeypatch.setattr(lerobot.LeRobotSource, "frames", broken_first_episode)
    options = ExtractOptions(out=str(tmp_path / "q.zarr"), frames_per_shard=4, target_dtype="int8",
                             on_error="skip-episode", progress=False)  # fmt: skip
    summary = extract(SourceSpec(root=str(sample_dataset)), tiny_teacher, options)
    assert summary.published and {q["episode"] for q in summary.quarantined} == {0}
    store = open_store(summary.store)
    book = store.book
    assert book.record(TOP, 0).quantiser is None and book.record(TOP, 2).quantiser == book.encoding_state(TOP).digest
    assert store.targets(TOP, range(5, 19)).dtype == np.float16
    with pytest.raises(StoreError, match="episode 0 is quarantined"):
        store.targets(TOP, [0])


def test_a_quantiser_that_is_not_the_one_a_shard_was_encoded_with_is_refused(stores, tmp_path):
    import shutil

    copy = Path(shutil.copytree(stores["int8"], tmp_path / "s.zarr"))
    path = copy / TOP / "features" / "_quantiser.json"
    data = json.loads(path.read_text())
    data["mean"][0] += 1.0
    path.write_text(json.dumps(data))
    with pytest.raises(StoreError, match="_quantiser.json: its mean and seed do not match its digest"):
        open_store(copy).targets(TOP, [0])
    other = Int8Quantiser(np.asarray(data["mean"], dtype=np.float32), ROTATION_SEED)
    path.write_text(other.to_json())
    with pytest.raises(StoreError, match=f"shard 0 of {TOP} was encoded with quantiser sha256:.*not the camera's"):
        open_store(copy).targets(TOP, [0])


def _rewrite_quantiser(store: Path, text: str) -> None:
    """The camera's quantiser file replaced by ``text``, and every record of the camera edited to name its digest
    (what an attacker who edits the records too does)."""
    (store / TOP / "features" / "_quantiser.json").write_text(text)
    try:
        digest = json.loads(text)["digest"]
    except (TypeError, KeyError, ValueError):
        return
    for path in (store / TOP / "features").glob("_records/*.json"):
        record = json.loads(path.read_text())
        if record["quantiser"] is not None:
            path.write_text(json.dumps(record | {"quantiser": digest}))


@pytest.mark.parametrize("junk", [
    "[]", "7", '"quantiser"', '{"format": "featcache-int8-hadamard-1"}',
    Int8Quantiser(np.full(128, np.nan, dtype=np.float32), ROTATION_SEED).to_json(),
    Int8Quantiser(np.full(128, np.inf, dtype=np.float32), ROTATION_SEED).to_json(),
    Int8Quantiser(np.full(128, 1e30, dtype=np.float32), ROTATION_SEED).to_json(),
    Int8Quantiser(np.zeros(64, dtype=np.float32), ROTATION_SEED).to_json(),
])  # fmt: skip
def test_a_quantiser_that_makes_no_sense_is_refused_in_one_line_and_fails_verify(stores, junk, tmp_path):
    import shutil

    copy = Path(shutil.copytree(stores["int8"], tmp_path / "s.zarr"))
    _rewrite_quantiser(copy, junk)
    with pytest.raises(StoreError, match=r"_quantiser.json: (not a quantiser|quantiser format)") as refused:
        open_store(copy).targets(TOP, [0])
    assert "\n" not in str(refused.value)
    result = CliRunner().invoke(main, ["verify", str(copy)])
    assert result.exit_code != 0 and json.loads(result.stdout)["ok"] is False
    assert "_quantiser.json" in result.stderr and "Traceback" not in result.output


def test_rows_that_decode_to_inf_fail_verify_and_are_never_served(stores, tmp_path):
    """Valid codes with a huge finite scale, the shard's record edited to match: every byte-level check passes."""
    import shutil

    from featcache.fsutil import checksum_file

    copy = Path(shutil.copytree(stores["int8"], tmp_path / "s.zarr"))
    store = open_store(copy)
    _, rows = store.recorded_rows(TOP, 1)
    rows = rows.copy()
    rows[0, :, :-2] = 127
    rows[0, :, -2:] = np.array([np.finfo(np.float16).max], dtype="<f2").view(np.int8)
    shard_file = copy / store.layout.shard_key(TOP, 1)
    shard_file.write_bytes(store.codec(TOP).encode(1, rows))
    record_path = copy / store.layout.record_path(TOP, 1)
    checksum, nbytes = checksum_file(shard_file)
    record_path.write_text(json.dumps(json.loads(record_path.read_text()) | {"checksum": checksum, "nbytes": nbytes}))
    result = CliRunner().invoke(main, ["verify", str(copy)])
    assert result.exit_code != 0, result.output
    assert "shard 1 of features decodes to non-finite rows at frames [4]" in result.stderr
    with pytest.raises(StoreError, match="frames 4 decode to non-finite rows"):
        open_store(copy).targets(TOP, [3, 4])
    assert open_store(copy).targets(TOP, [3, 5]).dtype == np.float16


def test_mixed_dtypes_are_refused(stores, sample_dataset, tmp_path):
    args = ["extract", "--root", str(sample_dataset), "--teacher", "vggt-tiny", "--random-init", "--seed", "1",
            "--grid", "4x4", "--frames-per-shard", "4"]  # fmt: skip
    result = CliRunner().invoke(main, [*args, "--target-dtype", "int8", "--out", str(stores["float16"])])
    assert result.exit_code == 2 and "layout.dtype" in result.output and "float16" in result.output, result.output
    result = CliRunner().invoke(main, ["extract", "--root", str(sample_dataset), "--teacher", "univla-lam-tiny",
                                       "--random-init", "--target-dtype", "int8", "--out", str(tmp_path / "l.zarr")])
    assert result.exit_code == 2 and "--target-dtype int8: the latent_actions array is stored as uint8 only" in (
        result.output)  # fmt: skip
    assert not (tmp_path / "l.zarr").exists()
    with pytest.raises(StoreError, match="out must be a C-contiguous float16 array"):
        open_store(stores["int8"]).targets(TOP, [0, 1], out=np.empty((2, 16, 130), dtype=np.int8))


def _shard_bytes(store: Path) -> dict[str, bytes]:
    return {str(p.relative_to(store)): p.read_bytes() for p in sorted(store.glob("*/features/c/**/*")) if p.is_file()}


def test_conversion_equals_extraction_and_is_resumable_byte_stable_and_locked(stores, monkeypatch, tmp_path):
    from featcache.store import StoreWriter

    converted = tmp_path / "converted.zarr"
    summary = convert_store(stores["float16"], converted, "int8", array="features")
    assert summary.published and summary.shards_converted == 2 * 5
    assert _shard_bytes(converted) == _shard_bytes(stores["int8"])  # the same bytes as an int8 extraction
    # Cut short after three shards: nothing published; the rerun converts only the rest, to the same bytes.
    written = []
    original = StoreWriter.write_shard

    def fail_after_three(self, *args, **kwargs):
        if len(written) == 3:
            raise KeyboardInterrupt
        written.append(args[:2])
        return original(self, *args, **kwargs)

    monkeypatch.setattr(StoreWriter, "write_shard", fail_after_three)
    cut = tmp_path / "cut.zarr"
    with pytest.raises(KeyboardInterrupt):
        convert_store(stores["float16"], cut, "int8", array="features")
    assert open_store(cut).published is None
    monkeypatch.setattr(StoreWriter, "write_shard", original)
    resumed = convert_store(stores["float16"], cut, "int8", array="features")
    assert (resumed.shards_skipped, resumed.shards_converted) == (3, 7)
    assert _shard_bytes(cut) == _shard_bytes(converted)
    assert np.array_equal(open_store(cut).targets(TOP, range(19)), open_store(converted).targets(TOP, range(19)))
    with lock_held_elsewhere(tmp_path / "locked.zarr"), pytest.raises(LockHeldError):
        convert_store(stores["float16"], tmp_path / "locked.zarr", "int8", array="features")
    with pytest.raises(BadInputError, match="its features array is int8 already"):
        convert_store(stores["int8"], tmp_path / "again.zarr", "int8", array="features")
    # Never back to float16: the rows would carry the quantisation error under an extraction's name.
    with pytest.raises(BadInputError, match="convert re-encodes exact rows only"):
        convert_store(converted, tmp_path / "back.zarr", "float16", array="features")


def test_convert_carries_the_other_arrays_and_refuses_what_is_not_finished(stores, lam_config_file, sample_dataset,
                                                                           tmp_path):  # fmt: skip
    import shutil

    from featcache.teachers.registry import resolve_teacher

    store = Path(shutil.copytree(stores["float16"], tmp_path / "both.zarr"))
    lam = resolve_teacher("univla-lam", config=str(lam_config_file), random_init=True, lam_window=3)
    extract(SourceSpec(root=str(sample_dataset)), lam, ExtractOptions(out=str(store), frames_per_shard=4, progress=False))
    result = CliRunner().invoke(main, ["convert", str(store), "--target-dtype", "int8", "--out", str(tmp_path / "n.zarr")])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["carried_arrays"] == ["latent_actions"]
    codes = open_store(tmp_path / "n.zarr", array="latent_actions")
    assert np.array_equal(codes.targets(TOP, range(19)), open_store(store, array="latent_actions").targets(TOP, range(19)))
    with pytest.raises(BadInputError, match="holds a store that is not a conversion of .* cut short"):
        # An int8 extraction is not resumed as a conversion.
        convert_store(store, stores["int8"], "int8", array="features")
    unfinished = tmp_path / "unfinished.zarr"
    extract(SourceSpec(root=str(sample_dataset)), lam, ExtractOptions(out=str(unfinished), frames_per_shard=4,
                                                                      progress=False, publish=False))  # fmt: skip
    with pytest.raises(BadInputError, match="is not complete .* finish it"):
        convert_store(unfinished, tmp_path / "u8.zarr", "uint8", array="latent_actions")


def test_convert_refuses_to_carry_a_damaged_array_and_publishes_nothing(stores, lam_config_file, sample_dataset,
                                                                       tmp_path):  # fmt: skip
    import shutil

    from featcache.teachers.registry import resolve_teacher

    store = Path(shutil.copytree(stores["float16"], tmp_path / "both.zarr"))
    lam = resolve_teacher("univla-lam", config=str(lam_config_file), random_init=True, lam_window=3)
    extract(SourceSpec(root=str(sample_dataset)), lam, ExtractOptions(out=str(store), frames_per_shard=4, progress=False))
    codes = open_store(store, array="latent_actions")
    shard_file = store / codes.layout.shard_key(TOP, 2)
    data = bytearray(shard_file.read_bytes())
    data[3] ^= 0x01
    shard_file.write_bytes(bytes(data))
    out = tmp_path / "n.zarr"
    result = CliRunner().invoke(main, ["convert", str(store), "--target-dtype", "int8", "--out", str(out)])
    assert result.exit_code == 1, result.output
    message = result.stderr.strip()
    assert "\n" not in message and "the latent_actions array carried from" in message, message
    assert f"shard 2 of {TOP}" in message and "fails its checksum" in message and "nothing is published" in message
    assert open_store(out).published is None
    shard_file.write_bytes(bytes(data[:3] + bytes([data[3] ^ 0x01]) + data[4:]))  # repaired: the conversion resumes
    result = CliRunner().invoke(main, ["convert", str(store), "--target-dtype", "int8", "--out", str(out)])
    assert result.exit_code == 0 and json.loads(result.stdout)["carried_arrays"] == ["latent_actions"], result.output


def test_a_conversion_resumed_after_its_source_grew_says_what_to_do(tiny_teacher, monkeypatch, tmp_path):
    from featcache.sample import append_sample_episodes, write_sample_dataset
    from featcache.store import StoreWriter

    dataset = write_sample_dataset(tmp_path / "dataset", lengths=[5, 3], cameras={TOP: "video"}, image_size=(48, 64))
    source, out = tmp_path / "s.zarr", tmp_path / "int8.zarr"
    options = ExtractOptions(out=str(source), frames_per_shard=4, progress=False)
    extract(SourceSpec(root=str(dataset)), tiny_teacher, options)
    original = StoreWriter.write_shard

    def interrupted(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(StoreWriter, "write_shard", interrupted)
    with pytest.raises(KeyboardInterrupt):
        convert_store(source, out, "int8", array="features")
    monkeypatch.setattr(StoreWriter, "write_shard", original)
    append_sample_episodes(dataset, [4], seed=5)
    extract(SourceSpec(root=str(dataset)), tiny_teacher, options)  # the source grows by an episode
    result = CliRunner().invoke(main, ["convert", str(source), "--target-dtype", "int8", "--out", str(out)])
    message = result.stderr.strip()
    assert result.exit_code == 2 and "\n" not in message, result.output
    assert f"remove the unfinished {out} and convert again" in message and "held 2 episodes" in message
    assert "--overwrite" not in message and "…" not in message
    assert open_store(source).provenance.dataset.fingerprint in message
