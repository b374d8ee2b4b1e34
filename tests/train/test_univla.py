"""The student is UniVLA: the release's keys and shapes, UniVLA's own outputs, and its checkpoint layout both ways."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from glad_train.errors import CheckpointError, ConfigError
from glad_train.model.univla import UNUSED_HEAD, UniVLA, build_univla, load_univla, pixel_values, save_univla

TOLERANCE = 1e-4  # relative: max |ours - UniVLA's| / max |UniVLA's|
UNIVLA_7B_PARAMETERS = 7_541_237_184
# LLaMA-2-7B as UniVLA-7B holds it (vocabulary 32000 padded to a multiple of 64).
LLAMA2_7B = {"hidden_size": 4096, "intermediate_size": 11008, "num_hidden_layers": 32, "num_attention_heads": 32,
             "num_key_value_heads": 32, "max_position_embeddings": 4096, "rms_norm_eps": 1e-5, "vocab_size": 32064}


def relative_error(ours: torch.Tensor, reference: torch.Tensor) -> float:
    return ((ours.float() - reference).abs().max() / reference.abs().max()).item()


@pytest.fixture(scope="module")
def tiny_dir(reference_dir) -> Path:
    return reference_dir / "univla_tiny_ref_a"


@pytest.fixture(scope="module")
def towers(tiny_dir) -> list[dict[str, int]]:
    """The fixture's tower sizes, given there as ``[embed_dim, depth, num_heads]``."""
    sizes = json.loads((tiny_dir / "univla_tiny_ref_a.json").read_text())
    return [dict(zip(("embed_dim", "depth", "num_heads"), sizes[tower], strict=True)) for tower in ("dino", "siglip")]


@pytest.fixture(scope="module")
def tiny_io(tiny_dir) -> dict[str, torch.Tensor]:
    return load_file(tiny_dir / "univla_tiny_ref_a.io.safetensors")


@pytest.fixture(scope="module")
def tiny_model(tiny_dir, towers) -> UniVLA:
    return load_univla(tiny_dir, towers=towers).eval()


def forward(model: UniVLA, io: dict[str, torch.Tensor], **kwargs):
    """UniVLA's own training call."""
    return model(input_ids=io["input_ids"], attention_mask=io["attention_mask"], pixel_values=io["pixel_values"],
                 labels=io["labels"], **kwargs)


@pytest.fixture(scope="module")
def tiny_outputs(tiny_model, tiny_io) -> dict[str, torch.Tensor]:
    """Ours, under the fixture's names."""
    with torch.no_grad():
        out = forward(tiny_model, tiny_io, output_hidden_states=True)
        ours = {"loss": out.loss.reshape(1), "logits_last8": out.logits[:, -8:],
                "vision_patches": tiny_model.vision_backbone(tiny_io["pixel_values"]),
                "projector_features": out.projector_features}
    ours |= {f"hidden_states_{i}_image": h[:, tiny_model.image_positions] for i, h in enumerate(out.hidden_states)}
    return ours


def write_checkpoint(folder: Path, config: Path, state: dict[str, torch.Tensor]) -> Path:
    folder.mkdir()
    shutil.copy(config, folder / "config.json")
    save_file(state, folder / "model.safetensors", metadata={"format": "pt"})
    return folder


def seven_b_config(tiny_dir: Path) -> dict:
    """UniVLA-7B's config.json (not in the reference): the tiny one with LLaMA-2-7B's text config; towers at size."""
    config = json.loads((tiny_dir / "config.json").read_text())
    config["text_config"] = config["text_config"] | LLAMA2_7B
    return config


# --- parity with UniVLA's recorded outputs ------------------------------------------------------------------------

def test_pixel_values_are_the_processors(tiny_io):
    assert torch.equal(pixel_values(tiny_io["images_uint8"]), tiny_io["pixel_values"])


def test_other_frame_sizes_are_resized_to_224():
    grey = torch.full((2, 3, 96, 160), 200, dtype=torch.uint8)
    assert torch.equal(pixel_values(grey), pixel_values(torch.full((2, 3, 224, 224), 200, dtype=torch.uint8)))


def test_outputs_equal_univlas(tiny_outputs, tiny_io):
    recorded = sorted(key for key in tiny_io if key.startswith("hidden_states_"))
    assert recorded == sorted(key for key in tiny_outputs if key.startswith("hidden_states_"))  # 1 + 3 blocks
    errors = {key: relative_error(ours, tiny_io[key]) for key, ours in tiny_outputs.items()}
    assert max(errors.values()) <= TOLERANCE, errors


def test_sequence_is_bos_image_text(tiny_model, tiny_io):
    assert tiny_model.image_positions == slice(1, 257)
    with torch.no_grad():
        out = forward(tiny_model, tiny_io)
    batch, length = tiny_io["input_ids"].shape
    assert out.logits.shape == (batch, 1 + 256 + length - 1, 32064)
    assert out.hidden_states is None


def test_every_trainable_tensor_gets_a_gradient(tiny_dir, towers, tiny_io):
    """The towers' last block and norm and SigLIP's attn_pool never run, so they are frozen, and only they are."""
    model = load_univla(tiny_dir, towers=towers)
    forward(model, tiny_io).loss.backward()
    no_gradient = [name for name, p in model.named_parameters() if p.requires_grad and p.grad is None]
    frozen = {name for name, p in model.named_parameters() if not p.requires_grad}
    assert no_gradient == []
    assert {name.split(".")[2] for name in frozen} == {"blocks", "norm", "attn_pool"}
    assert all(".blocks.2." in name for name in frozen if ".blocks." in name)  # depth 3: block 2 is the last


# --- the released layout --------------------------------------------------------------------------------------------

def test_7b_has_the_release_keys_and_shapes(reference_dir, tiny_dir):
    rows = [line.split("\t") for line in (reference_dir / "univla_7b_state_dict.tsv").read_text().splitlines()]
    release = {key: tuple(int(n) for n in shape.split("x")) for key, shape, _ in rows}
    with torch.device("meta"):
        model = build_univla(seven_b_config(tiny_dir))
    assert {key: tuple(value.shape) for key, value in model.state_dict().items()} == release
    assert sum(p.numel() for p in model.parameters()) == UNIVLA_7B_PARAMETERS
    assert model.num_patches == 256


def test_unknown_tower_override_is_refused(tiny_dir):
    with pytest.raises(ConfigError, match="mlp_ratio"):
        build_univla(tiny_dir / "config.json", towers=[{"mlp_ratio": 2.0}, {}])


# --- strict loading ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_state(tiny_dir) -> dict[str, torch.Tensor]:
    return load_file(tiny_dir / "model.safetensors")


def test_a_missing_tensor_is_named(tmp_path, tiny_dir, towers, tiny_state):
    state = {k: v for k, v in tiny_state.items() if k != "projector.fc2.bias"}
    folder = write_checkpoint(tmp_path / "ckpt", tiny_dir / "config.json", state)
    with pytest.raises(CheckpointError, match=r"lacks projector\.fc2\.bias"):
        load_univla(folder, towers=towers)


def test_an_unexpected_tensor_is_named(tmp_path, tiny_dir, towers, tiny_state):
    state = tiny_state | {"vision_backbone.featurizer.head.weight": torch.zeros(4, 32)}
    folder = write_checkpoint(tmp_path / "ckpt", tiny_dir / "config.json", state)
    with pytest.raises(CheckpointError, match=r"does not have: vision_backbone\.featurizer\.head\.weight"):
        load_univla(folder, towers=towers)


def test_another_shape_is_named(tmp_path, tiny_dir, towers, tiny_state):
    state = tiny_state | {"projector.fc3.bias": torch.zeros(65)}
    folder = write_checkpoint(tmp_path / "ckpt", tiny_dir / "config.json", state)
    with pytest.raises(CheckpointError, match=r"projector\.fc3\.bias \(65,\) \(expected \(64,\)\)"):
        load_univla(folder, towers=towers)


def test_attn_pool_is_optional(tmp_path, tiny_dir, towers, tiny_state, tiny_io):
    state = {k: v for k, v in tiny_state.items() if not k.startswith(UNUSED_HEAD)}
    assert len(state) < len(tiny_state)
    model = load_univla(write_checkpoint(tmp_path / "ckpt", tiny_dir / "config.json", state), towers=towers)
    pool = model.vision_backbone.fused_featurizer.attn_pool
    assert all(torch.count_nonzero(p) == 0 for p in pool.parameters())
    with torch.no_grad():
        patches = model.vision_backbone(tiny_io["pixel_values"])
    assert relative_error(patches, tiny_io["vision_patches"]) <= TOLERANCE


# --- saving ----------------------------------------------------------------------------------------------------

def test_sharded_round_trip(tmp_path, tiny_model, towers):
    folder = tmp_path / "saved"
    save_univla(tiny_model, folder, max_shard_size=3_000_000)
    index = json.loads((folder / "model.safetensors.index.json").read_text())
    shards = sorted(set(index["weight_map"].values()))
    assert len(shards) >= 3 and not (folder / "model.safetensors").exists()
    assert shards[0] == f"model-00001-of-{len(shards):05d}.safetensors"
    tensors = tiny_model.state_dict().values()
    assert index["metadata"]["total_size"] == sum(t.numel() * t.element_size() for t in tensors)
    with safe_open(folder / shards[0], framework="pt") as shard:
        assert shard.metadata() == {"format": "pt"}  # transformers' from_pretrained needs it
    assert json.loads((folder / "config.json").read_text()) == tiny_model.config

    loaded = load_univla(folder, towers=towers)
    original, again = tiny_model.state_dict(), loaded.state_dict()
    assert original.keys() == again.keys()
    assert all(torch.equal(original[key], again[key]) for key in original)

    with pytest.raises(CheckpointError, match="already holds a checkpoint"):
        save_univla(tiny_model, folder)

    index["weight_map"]["projector.fc9.weight"] = shards[0]
    (folder / "model.safetensors.index.json").write_text(json.dumps(index))
    with pytest.raises(CheckpointError, match=r"places projector\.fc9\.weight in model-00001"):
        load_univla(folder, towers=towers)


def test_tower_overrides_travel_in_the_saved_config(tmp_path, tiny_model, towers):
    """The fixture's tower sizes are not in UniVLA's config.json; a saved model records them, so it loads alone."""
    save_univla(tiny_model, tmp_path / "saved")
    assert json.loads((tmp_path / "saved" / "config.json").read_text())["timm_tower_overrides"] == towers
    original, again = tiny_model.state_dict(), load_univla(tmp_path / "saved").state_dict()
    assert original.keys() == again.keys() and all(torch.equal(original[key], again[key]) for key in original)


def test_a_bf16_checkpoint_loads(tmp_path, tiny_dir, towers, tiny_state, tiny_io, tiny_outputs):
    bf16 = {key: value.to(torch.bfloat16) for key, value in tiny_state.items()}
    folder = write_checkpoint(tmp_path / "bf16", tiny_dir / "config.json", bf16)
    model = load_univla(folder, towers=towers).eval()
    assert all(value.dtype == torch.bfloat16 for value in model.state_dict().values())
    as_fp32 = load_univla(folder, towers=towers, dtype=torch.float32)
    assert all(torch.equal(value, bf16[key].float()) for key, value in as_fp32.state_dict().items())
    with torch.no_grad():
        loss = forward(model, tiny_io).loss
    assert abs(loss.item() - tiny_outputs["loss"].item()) < 0.05 * tiny_outputs["loss"].item()
