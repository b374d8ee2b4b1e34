"""Pi3 as a second geometry teacher: equal to the official code on pi3_tiny_ref_a (encoder tokens, decoder features,
the pooled last-frame target, the preprocessing of three sizes), the released checkpoint's layout loaded strictly
with its heads ignored, and its features in their own array of the same store as VGGT's and the codes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

from featcache.cli import main
from featcache.errors import TeacherError, WeightsMismatchError
from featcache.teachers.pi3.config import PRESETS, Pi3Config
from featcache.teachers.pi3.preprocess import preprocess_frame, target_size
from featcache.teachers.pi3.weights import check_pi3_weights, load_pi3
from featcache.teachers.pi3.spec import Pi3Spec
from featcache.teachers.registry import resolve_teacher, spec_from_provenance
from featcache.teachers.common.pooled import pool_patch_tokens

FIXTURE = "pi3_tiny_ref_a"


@pytest.fixture(scope="module")
def fixture(reference_dir):
    folder = reference_dir / FIXTURE
    config = Pi3Config.from_dict(json.loads((folder / f"{FIXTURE}.json").read_text())["config"])
    return config, folder / f"{FIXTURE}.weights.safetensors", load_file(folder / f"{FIXTURE}.io.safetensors")


def _close(found: torch.Tensor, expected: torch.Tensor, relative: float) -> None:
    assert found.shape == expected.shape
    assert (found - expected).abs().max().item() <= relative * expected.abs().max().item()


def test_the_trunk_equals_the_official_code(fixture):
    config, weights, io = fixture
    trunk = load_pi3(weights, config)
    images = io["images_uint8"].float() / 255
    with torch.inference_mode():
        _close(trunk.encode(images), io["encoder_patch_tokens"], 1e-4)
        features = trunk(images)
        _close(features, io["decoder_features"], 1e-4)
        assert torch.equal(trunk.layer_output(images, -1), features)
        assert trunk.layer_output(images, 0).shape == features.shape and not torch.equal(trunk.layer_output(images, 0),
                                                                                          features)  # fmt: skip
    _close(pool_patch_tokens(features[:, -1, config.patch_start_idx:], 18, 18, (16, 16)),
           io["last_frame_patch_tokens_pooled16"], 1e-4)  # fmt: skip


@pytest.mark.parametrize("size", ["256x256", "480x640", "224x320"])
def test_preprocessing_equals_pi3s_own(fixture, size):
    _, _, io = fixture
    frame = io[f"preprocess_{size}_uint8"].numpy()
    expected = io[f"preprocess_{size}_pi3"]
    assert target_size(*frame.shape[:2]) == tuple(expected.shape[1:])
    _close(preprocess_frame(frame), expected, 1e-6)


def test_the_teacher_target_is_the_pooled_last_frame_of_the_reference(fixture):
    config, weights, io = fixture
    spec = Pi3Spec("pi3-custom", config, resolve_teacher("pi3-tiny", random_init=True).target, weights=str(weights))
    teacher = spec.build("cpu")
    with torch.inference_mode():
        target = teacher.encode(io["images_uint8"])  # already Pi3-sized: 252x252, two frames, the last one's target
    _close(target, io["last_frame_patch_tokens_pooled16"], 1e-4)


def _released_state_dict(reference_dir) -> dict[str, torch.Tensor]:
    rows = [line.split("\t") for line in (reference_dir / "pi3_state_dict.tsv").read_text().splitlines()]
    return {key: torch.empty([int(n) for n in shape.split("x")], device="meta") for key, shape in rows}


def test_the_pi3_preset_fits_the_released_checkpoint_its_heads_ignored(reference_dir):
    state = _released_state_dict(reference_dir)
    assert len(state) == 1210
    trunk = {k: v for k, v in state.items() if k.startswith(("encoder.", "decoder.", "register_token"))}
    assert sum(v.numel() for v in trunk.values()) == 757_923_840
    assert set(PRESETS["pi3"].tensor_shapes()) == set(trunk)
    assert all(tuple(trunk[k].shape) == shape for k, shape in PRESETS["pi3"].tensor_shapes().items())


def test_a_missing_or_misshaped_trunk_tensor_is_named(fixture, tmp_path):
    from safetensors.torch import save_file

    config, weights, _ = fixture
    state = load_file(weights)
    missing = {k: v for k, v in state.items() if k != "decoder.3.attn.qkv.weight"}
    with pytest.raises(WeightsMismatchError, match=r"missing 1: decoder.3.attn.qkv.weight"):
        load_pi3(missing, config)
    misshaped = state | {"register_token": torch.zeros(1, 1, 4, 64)}
    path = tmp_path / "bad.safetensors"
    save_file(misshaped, path)
    with pytest.raises(WeightsMismatchError, match=r"mis-shaped 1: register_token \(checkpoint \[1, 1, 4, 64\]"):
        check_pi3_weights(path, config)
    with pytest.raises(WeightsMismatchError, match="not a Pi3 checkpoint"):
        load_pi3({"aggregator.camera_token": torch.zeros(1)}, config)


def test_layer_counts_decoder_pairs_and_the_spec_round_trips():
    spec = resolve_teacher("pi3-tiny", random_init=True, layer=-2, grid=(16, 16))
    assert isinstance(spec, Pi3Spec) and spec.array == "pi3_features" and spec.row_shape == (256, 128)
    assert spec_from_provenance(spec.provenance()) == spec
    assert spec.provenance()["preprocessing"].startswith("pi3-lanczos")
    with pytest.raises(TeacherError, match="--layer 2 out of range for a teacher of depth 2"):
        resolve_teacher("pi3-tiny", random_init=True, layer=2)


def test_one_store_holds_vggts_and_pi3s_features_and_the_codes(sample_dataset, lam_config_file, tmp_path):
    from featcache.store import open_store

    store = tmp_path / "ablation.zarr"
    common = ["--root", str(sample_dataset), "--random-init", "--frames-per-shard", "8", "--out", str(store)]
    for teacher in (["--teacher", "vggt-tiny", "--grid", "4x4"], ["--teacher", "pi3-tiny", "--grid", "4x4"],
                    ["--teacher", "univla-lam", "--teacher-config", str(lam_config_file), "--lam-window", "3"]):
        result = CliRunner().invoke(main, ["extract", *common, *teacher], catch_exceptions=False)
        assert result.exit_code == 0, result.output
    arrays = {name: open_store(store, array=name) for name in ("features", "pi3_features", "latent_actions")}
    assert {a.provenance.teacher.name for a in arrays.values()} == {"vggt-tiny", "pi3-tiny", "lam-custom"}
    vggt, pi3 = arrays["features"].targets(arrays["features"].cameras[0], range(19)), arrays["pi3_features"].targets(
        arrays["features"].cameras[0], range(19))  # fmt: skip
    assert vggt.shape == pi3.shape and not np.allclose(vggt, pi3)
    result = CliRunner().invoke(main, ["verify", str(store), "--recompute", "2"])
    assert result.exit_code == 0 and set(json.loads(result.stdout)["arrays"]) == set(arrays)
