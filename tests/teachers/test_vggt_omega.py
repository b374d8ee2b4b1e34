"""VGGT-Ω's trunk: equal to the official code on vggt_omega_tiny_ref_a (every cached layer, the camera and register
tokens, the pooled last-frame grid, the patch embedding and both RoPE tables), its preprocessing equal to
``load_and_preprocess_images`` at four image shapes, two modes and two resolutions, and the released checkpoints'
layout loaded strictly (``.pt`` and safetensors, heads ignored, ``bias_mask`` taken from the file)."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch
from safetensors.torch import load_file, save_file

from featcache.errors import TeacherError, WeightsMismatchError
from featcache.teachers.common.checkpoints import file_sha256
from featcache.teachers.common.dinov2 import imagenet_normalize
from featcache.teachers.common.pooled import pool_patch_tokens
from featcache.teachers.vggt_omega import (
    DinoV3Config,
    VGGTOmegaConfig,
    check_vggt_omega_weights,
    load_vggt_omega,
    preprocess,
    random_vggt_omega,
    target_size,
)

FIXTURE = "vggt_omega_tiny_ref_a"
SIZES = ["256x256", "480x640", "224x320", "120x301"]


@pytest.fixture(scope="module")
def reference(reference_dir):
    meta = json.loads((reference_dir / f"{FIXTURE}.json").read_text())
    io = load_file(reference_dir / f"{FIXTURE}.io.safetensors")
    return meta, reference_dir / f"{FIXTURE}.weights.safetensors", io


@pytest.fixture(scope="module")
def trunk(reference):
    meta, weights, _ = reference
    return load_vggt_omega(meta["config"], weights)


def _relative_error(ours: torch.Tensor, expected: torch.Tensor) -> float:
    """The reference's bar: max absolute error over the max absolute reference value."""
    assert ours.shape == expected.shape
    return ((ours - expected).abs().max() / expected.abs().max()).item()


def test_every_cached_layer_and_the_targets_equal_the_official_code(reference, trunk):
    meta, _, io = reference
    images = io["images_uint8"].float() / 255
    with torch.no_grad():
        outputs = trunk(images)
    cached = meta["config"]["cached_layer_indices"]
    assert len(outputs) == len(cached)
    for layer, output in zip(cached, outputs, strict=True):
        assert _relative_error(output, io[f"layer_{layer}"]) <= 1e-4, layer
    start = meta["patch_token_start"]
    assert trunk.patch_start_idx == start
    assert _relative_error(outputs[-1][:, :, :start], io["camera_and_register_tokens"]) <= 1e-4
    rows, cols = meta["grid"]
    pooled = pool_patch_tokens(outputs[-1][:, -1, start:], rows, cols, (16, 16))
    assert _relative_error(pooled, io["last_frame_patch_tokens_pooled16"]) <= 1e-4


def test_the_patch_embedding_and_the_rope_tables_equal_the_official_code(reference, trunk):
    meta, _, io = reference
    images = io["images_uint8"].float() / 255
    rows, cols = meta["grid"]
    with torch.no_grad():
        patches = trunk.patch_embed(imagenet_normalize(images).flatten(0, 1))
    assert _relative_error(patches, io["patch_embed_patch_tokens"]) <= 1e-4
    for name, rope, prefix in (("aggregator", trunk.rope_embed, 17), ("patch_embed", trunk.patch_embed.rope_embed, 5)):
        tables = rope.tables(rows, cols, prefix)
        assert torch.equal(tables.cos[:prefix], torch.ones_like(tables.cos[:prefix]))  # the tokens in front: as is
        assert not tables.sin[:prefix].any()
        half = tables.sin.shape[1] // 2
        # The rotation's sign unfolded from the sines:
        sin = torch.cat((-tables.sin[prefix:, :half], tables.sin[prefix:, half:]), dim=1)
        assert (sin - io[f"rope_sin_{name}"]).abs().max() <= 1e-6
        assert (tables.cos[prefix:] - io[f"rope_cos_{name}"]).abs().max() <= 1e-6


def test_layer_output_is_one_blocks_output_without_the_rest(reference, trunk):
    meta, _, io = reference
    images = io["images_uint8"][..., :64, :96].float() / 255  # a corner: the same model, faster
    cached = meta["config"]["cached_layer_indices"]
    with torch.no_grad():
        outputs = trunk(images)
        assert torch.equal(trunk.layer_output(images, cached[0]), outputs[0])
        assert torch.equal(trunk.layer_output(images, -1), outputs[-1])
        # Block 1 is a register-attention block: its inter-frame half passes the frame half's patch tokens on.
        register_block = trunk.layer_output(images, 1)
        frame_half, inter_half = register_block.chunk(2, dim=-1)
        assert torch.equal(frame_half[:, :, 17:], inter_half[:, :, 17:])
        assert not torch.equal(frame_half[:, :, :17], inter_half[:, :, :17])
    with pytest.raises(TeacherError, match="layer 6 out of range for a VGGT-Omega of depth 6"):
        trunk.layer_output(images, 6)
    with pytest.raises(TeacherError, match="multiples of 16"):
        trunk(images[..., :60, :])


def test_sequences_are_apart_and_only_the_first_frame_is_special(trunk):
    # No positions across frames: swapping two frames after the first swaps their outputs, and nothing else.
    frames = torch.rand(2, 3, 3, 48, 64, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        together = trunk(frames)
        alone = trunk(frames[1:])
        swapped = trunk(frames[:, [0, 2, 1]])
    for both, second, other_order in zip(together, alone, swapped, strict=True):
        torch.testing.assert_close(both[1:], second, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(other_order, both[:, [0, 2, 1]], rtol=1e-5, atol=1e-5)
    assert not torch.allclose(swapped[-1][:, 0], trunk(frames[:, [1, 0, 2]])[-1][:, 1], atol=1e-3)


@pytest.mark.parametrize("size", SIZES)
@pytest.mark.parametrize("mode", ["balanced", "max_size"])
@pytest.mark.parametrize("resolution", [256, 512])
def test_preprocessing_equals_load_and_preprocess_images(reference_dir, size, mode, resolution):
    files = load_file(reference_dir / f"vggt_omega_preprocess_ref_{size}.safetensors")
    frame = files["uint8_rgb"].numpy()
    expected = files[f"{mode}_{resolution}"].float() / 255
    assert target_size(*frame.shape[:2], resolution, mode) == tuple(expected.shape[1:])
    ours = preprocess(frame, resolution, mode)
    assert ours.dtype == torch.float32 and torch.equal(ours, expected)


def test_a_frame_at_the_target_size_is_its_pixels(reference_dir):
    frame = load_file(reference_dir / "vggt_omega_preprocess_ref_256x256.safetensors")["uint8_rgb"].numpy()
    assert torch.equal(preprocess(frame, 256, "balanced"), torch.from_numpy(frame).permute(2, 0, 1).float() / 255)
    with pytest.raises(TeacherError, match="mode must be one of balanced, max_size, got 'crop'"):
        preprocess(frame, 256, "crop")
    with pytest.raises(TeacherError, match="resolution must be a positive multiple of 16, got 250"):
        preprocess(frame, 250, "balanced")


def test_the_config_reads_the_fixture_and_round_trips(reference):
    meta, _, _ = reference
    config = VGGTOmegaConfig.from_dict(meta["config"])
    assert config.patch_start_idx == 17 and config.feature_dim == 128
    assert config.cached_layer_indices == (2, 4, 5) and config.patch_embed.n_storage_tokens == 4
    assert VGGTOmegaConfig.from_dict(config.to_dict()) == config
    assert json.loads(json.dumps(config.to_dict())) == meta["config"]
    with pytest.raises(TeacherError, match="unknown VGGT-Omega config field.*patch_embed.n_registers"):
        VGGTOmegaConfig.from_dict(meta["config"] | {"patch_embed": {"n_registers": 4}})
    with pytest.raises(TeacherError, match="rope_normalize_coords must be 'max', got 'min'"):
        VGGTOmegaConfig.from_dict(meta["config"] | {"rope_normalize_coords": "min"})
    with pytest.raises(TeacherError, match=r"cached_layer_indices \[2, 6\] must be increasing block indices"):
        VGGTOmegaConfig.from_dict(meta["config"] | {"cached_layer_indices": [2, 6]})


# --- the released checkpoints' layout ------------------------------------------------------------------------------


def _released_shapes(reference_dir) -> dict[str, tuple[int, ...]]:
    """Every tensor of vggt_omega_1b_512.pt, and the 256 checkpoint's text-alignment head (one row standing for its
    71, which the key list does not give)."""
    rows = [line.split("\t") for line in (reference_dir / "vggt_omega_state_dict.tsv").read_text().splitlines()]
    shapes = {key: tuple(int(n) for n in shape.split("x")) for key, shape in rows}
    return shapes | {"text_alignment_head.proj.weight": (1024, 2048)}


def test_the_default_config_is_the_released_trunk(reference_dir):
    released = _released_shapes(reference_dir)
    trunk = {k: v for k, v in released.items() if k.startswith("aggregator.")}
    assert len(released) == 1412 and len(trunk) == 1283
    assert VGGTOmegaConfig().tensor_shapes() == trunk
    with torch.device("meta"):
        state = {key: torch.empty(shape) for key, shape in released.items()}
    model = load_vggt_omega(VGGTOmegaConfig(), state)  # on the meta device: nothing allocated
    assert sum(p.numel() for p in model.parameters()) == 907_918_336
    assert sum(b.numel() for b in model.buffers()) == 908_139_552 - 907_918_336


def test_a_missing_or_misshaped_trunk_tensor_is_named_in_one_line(reference_dir):
    with torch.device("meta"):
        state = {key: torch.empty(shape) for key, shape in _released_shapes(reference_dir).items()}
        missing = {k: v for k, v in state.items() if k != "aggregator.inter_frame_blocks.9.attn.qkv.bias_mask"}
        misshaped = state | {"aggregator.register_token": torch.empty(1, 2, 4, 1024)}
        vggt_1b = state | {"aggregator.global_blocks.0.ls1.gamma": torch.empty(1024)}
    with pytest.raises(WeightsMismatchError) as missing_error:
        load_vggt_omega(VGGTOmegaConfig(), missing)
    assert str(missing_error.value) == ("the state dict does not fit the VGGT-Omega config: "
                                        "missing 1: aggregator.inter_frame_blocks.9.attn.qkv.bias_mask")  # fmt: skip
    with pytest.raises(WeightsMismatchError, match=r"mis-shaped 1: aggregator\.register_token \(checkpoint "
                                                   r"\[1, 2, 4, 1024\], config \[1, 2, 16, 1024\]\)"):  # fmt: skip
        load_vggt_omega(VGGTOmegaConfig(), misshaped)
    with pytest.raises(WeightsMismatchError, match=r"unexpected 1: aggregator\.global_blocks\.0\.ls1\.gamma"):
        load_vggt_omega(VGGTOmegaConfig(), vggt_1b)
    with pytest.raises(WeightsMismatchError, match="holds no 'aggregator.\\*' keys: not a VGGT-Omega checkpoint"):
        load_vggt_omega(VGGTOmegaConfig(), {"camera_head.x": torch.zeros(1)})


# The released trunk narrowed to 64 channels and 4 heads (d 16), its 24 blocks, 1283 tensor names and block kinds
# kept: a few MB instead of 4.6 GB.
NARROW = VGGTOmegaConfig(embed_dim=64, num_heads=4, patch_embed=DinoV3Config(embed_dim=64, num_heads=4))


def _narrow_checkpoint(reference_dir) -> dict[str, torch.Tensor]:
    """Every released key, random values: the trunk at ``NARROW``'s shapes (masks and periods as released), the
    heads (ignored) shrunk to at most 4 per axis."""
    released = _released_shapes(reference_dir)
    shapes = NARROW.tensor_shapes()
    assert set(shapes) == {k for k in released if k.startswith("aggregator.")}
    reference = random_vggt_omega(NARROW, seed=0).state_dict()
    generator = torch.Generator().manual_seed(1)
    state = {}
    for key, shape in released.items():
        if key in shapes:
            keep = key.endswith(("bias_mask", "periods"))
            state[key] = reference[key[len("aggregator.") :]] if keep else torch.randn(shapes[key], generator=generator)
        else:
            state[key] = torch.randn([min(n, 4) for n in shape], generator=generator)
    return state


def test_a_released_layout_checkpoint_loads_from_pt_and_safetensors(reference_dir, tmp_path):
    state = _narrow_checkpoint(reference_dir)
    pt_path, st_path = tmp_path / "vggt_omega_1b_256_text.pt", tmp_path / "vggt_omega_1b_256_text.safetensors"
    torch.save(state, pt_path)
    save_file(state, st_path)
    images = torch.rand(1, 2, 3, 48, 64, generator=torch.Generator().manual_seed(2))
    outputs = []
    for path in (pt_path, st_path):
        check_vggt_omega_weights(path, NARROW)
        model = load_vggt_omega(NARROW, path)
        assert model.weights_sha256 == file_sha256(path) and not model.training
        with torch.no_grad():
            outputs.append(model(images))
    assert [tuple(o.shape) for o in outputs[0]] == [(1, 2, 17 + 12, 128)] * 4
    assert all(torch.equal(a, b) for a, b in zip(*outputs, strict=True))
    assert all(torch.isfinite(o).all() for o in outputs[0])


def test_a_checkpoint_file_missing_a_trunk_tensor_is_refused_naming_it(reference_dir, tmp_path):
    state = _narrow_checkpoint(reference_dir)
    del state["aggregator.patch_embed.storage_tokens"]
    for path, save in ((tmp_path / "m.pt", torch.save), (tmp_path / "m.safetensors", save_file)):
        save(state, path)
        for load in (check_vggt_omega_weights, lambda p, c: load_vggt_omega(c, p)):
            with pytest.raises(WeightsMismatchError, match=f"^{path} does not fit the VGGT-Omega config: missing 1: "
                                                           r"aggregator\.patch_embed\.storage_tokens$"):  # fmt: skip
                load(path, NARROW)


class _NotATensor:
    """What a pickle may hold besides tensors: ``weights_only=True`` refuses to build it."""


def test_a_pickle_holding_more_than_tensors_is_not_unpickled(tmp_path, reference):
    meta, weights, _ = reference
    path = tmp_path / "model.pt"
    torch.save(load_file(weights) | {"camera_head.config": _NotATensor()}, path)
    with pytest.raises(TeacherError, match="cannot read teacher weights .*model.pt"):
        load_vggt_omega(meta["config"], path)


def test_the_bias_mask_comes_from_the_checkpoint(reference):
    meta, weights, io = reference
    images = io["images_uint8"][..., :64, :96].float() / 255
    state = load_file(weights)
    key = "aggregator.frame_blocks.0.attn.qkv"
    dim = meta["config"]["embed_dim"]
    assert state[f"{key}.bias"][dim : 2 * dim].abs().min() > 0 and not state[f"{key}.bias_mask"][dim : 2 * dim].any()
    with torch.no_grad():
        expected = load_vggt_omega(meta["config"], state)(images)[-1]
        # The key third of the bias never reaches the keys through the released mask...
        key_bias = state | {f"{key}.bias": state[f"{key}.bias"].clone().index_fill_(0, torch.arange(dim, 2 * dim), 7.0)}
        assert torch.equal(load_vggt_omega(meta["config"], key_bias)(images)[-1], expected)
        # ...and a checkpoint with another mask gets what its mask says.
        unmasked = state | {f"{key}.bias_mask": torch.ones(3 * dim)}
        assert _relative_error(load_vggt_omega(meta["config"], unmasked)(images)[-1], expected) > 1e-3


def test_random_weights_are_seeded_and_finite():
    images = torch.rand(1, 1, 3, 32, 48, generator=torch.Generator().manual_seed(0))
    tiny = dataclasses.replace(NARROW, depth=3, register_attention_block_indices=(1,), cached_layer_indices=(0, 2),
                               patch_embed=dataclasses.replace(NARROW.patch_embed, depth=1))  # fmt: skip
    with torch.no_grad():
        first, again = random_vggt_omega(tiny, seed=5)(images), random_vggt_omega(tiny, seed=5)(images)
    assert all(torch.equal(a, b) and torch.isfinite(a).all() for a, b in zip(first, again, strict=True))
    assert math.prod(first[-1].shape) == 1 * 1 * (17 + 6) * 128
