"""Post-training's model pieces against UniVLA's own post-training step (tests/reference/univla_posttrain_ref_a):
the action decoder, LoRA on exactly UniVLA's modules, the adapter, the losses and their gradients."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from glad_train.errors import CheckpointError
from glad_train.model import ActionDecoder, apply_lora, load_action_decoder, load_univla, lora_targets
from glad_train.model.posttrain import action_losses


def relative_error(ours: torch.Tensor, reference: torch.Tensor) -> float:
    return float((ours - reference).norm() / reference.norm().clamp(min=1e-12))


@pytest.fixture(scope="module")
def post_dir(reference_dir) -> Path:
    return reference_dir / "univla_posttrain_ref_a"


@pytest.fixture(scope="module")
def towers(reference_dir) -> list[dict[str, int]]:
    sizes = json.loads((reference_dir / "univla_tiny_ref_a" / "univla_tiny_ref_a.json").read_text())
    return [dict(zip(("embed_dim", "depth", "num_heads"), sizes[tower], strict=True)) for tower in ("dino", "siglip")]


@pytest.fixture(scope="module")
def post_io(post_dir) -> dict[str, torch.Tensor]:
    return load_file(post_dir / "univla_posttrain_ref_a.io.safetensors")


@pytest.fixture(scope="module")
def reference_json(post_dir) -> dict:
    return json.loads((post_dir / "univla_posttrain_ref_a.json").read_text())


def test_the_decoder_has_univlas_keys_and_size():
    decoder = ActionDecoder(4096)
    assert sum(p.numel() for p in decoder.parameters()) == 12_640_340
    assert decoder.visual_pool.attn.heads == 8 and decoder(torch.zeros(2, 4, 4096), torch.zeros(2, 256, 4096)).shape == (
        2, 12, 7)
    assert {k.split(".")[0] for k in decoder.state_dict()} == {"visual_pool", "latent_action_pool", "proj"}


def test_a_decoder_file_with_a_missing_or_foreign_key_is_named(post_dir, tmp_path):
    state = torch.load(post_dir / "action_decoder.pt", weights_only=True)
    assert load_action_decoder(post_dir / "action_decoder.pt").visual_pool.projection.in_features == 64
    broken = dict(state)
    del broken["visual_pool.attn.q.weight"]
    broken["visual_pool.extra"] = torch.zeros(1)
    torch.save(broken, tmp_path / "broken.pt")
    with pytest.raises(CheckpointError, match="lacks visual_pool.attn.q.weight; holds foreign visual_pool.extra"):
        load_action_decoder(tmp_path / "broken.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot read the action decoder"):
        load_action_decoder(tmp_path / "junk.pt")


def test_lora_goes_on_exactly_univlas_modules(reference_dir, towers, reference_json):
    model = load_univla(reference_dir / "univla_tiny_ref_a", towers=towers)
    expected = reference_json["lora"]["modules_with_lora"]
    assert lora_targets(model) == sorted(expected)
    wrapped = apply_lora(model, rank=4)
    assert sorted(n.removeprefix("base_model.model.") for n, m in wrapped.named_modules() if hasattr(m, "lora_A")
                  and n.removeprefix("base_model.model.") in expected) == sorted(expected)  # fmt: skip
    lora = {n: p for n, p in wrapped.named_parameters() if "lora_" in n}
    assert sum(p.numel() for p in lora.values()) == reference_json["lora_trainable_parameters"]
    trainable = [n for n, p in wrapped.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n for n in trainable)
    # The towers' last block, norm and SigLIP's pooling head never run: their LoRA gets no gradient, here frozen.
    assert sorted({n.split(".lora_")[0] for n in lora} - {n.split(".lora_")[0] for n in trainable}) == sorted(
        f"base_model.model.{m}" for m in expected if ".blocks.2." in m or "attn_pool" in m)


def test_the_losses_and_gradients_equal_univlas(reference_dir, towers, post_dir, post_io):
    student = load_univla(reference_dir / "univla_tiny_ref_a", towers=towers, adapter=post_dir / "adapter")
    student.train()
    decoder = load_action_decoder(post_dir / "action_decoder.pt")
    losses = action_losses(student, decoder, input_ids=post_io["input_ids"], attention_mask=post_io["attention_mask"],
                           pixel_values=post_io["pixel_values"], labels=post_io["labels"],
                           actions=post_io["actions"])  # the student's config names <PAD>: 32000, as UniVLA's
    ours = {"ce_loss": losses.ce, "l1_loss": losses.l1, "l1_loss_first_step": losses.l1_first_step,
            "total_loss": losses.total, "pred_action": losses.pred_action,
            "logits_last8": losses.output.logits[:, -8:]}  # fmt: skip
    for name, value in ours.items():
        assert relative_error(value.detach().reshape(post_io[name].shape), post_io[name]) < 1e-4, name
    losses.total.backward()
    grads = {f"grad.action_decoder.{n}": p.grad for n, p in decoder.named_parameters()}
    grads |= {f"grad.{n}": p.grad for n, p in student.named_parameters()
              if p.requires_grad}  # fmt: skip
    recorded = [k for k in post_io if k.startswith("grad.")]
    assert len(recorded) == 32
    for name in recorded:
        assert relative_error(grads[name], post_io[name]) < 1e-4, name


def test_the_merged_model_is_what_univla_saves(reference_dir, towers, post_dir, post_io):
    student = load_univla(reference_dir / "univla_tiny_ref_a", towers=towers, adapter=post_dir / "adapter")
    merged = student.merge_and_unload().eval()
    with torch.no_grad():
        logits = merged(input_ids=post_io["input_ids"], attention_mask=post_io["attention_mask"],
                        pixel_values=post_io["pixel_values"]).logits[:, -8:]  # fmt: skip
    assert relative_error(logits, post_io["merged_logits_last8"]) < 1e-4


def test_a_folder_that_is_no_adapter_is_one_line(reference_dir, towers, tmp_path):
    with pytest.raises(CheckpointError, match="holds no adapter_config.json: not a peft adapter folder"):
        load_univla(reference_dir / "univla_tiny_ref_a", towers=towers, adapter=tmp_path)


def test_the_decoder_runs_in_float32_under_bf16_autocast(reference_dir, towers, post_dir, post_io):
    student = load_univla(reference_dir / "univla_tiny_ref_a", towers=towers, adapter=post_dir / "adapter")
    decoder = load_action_decoder(post_dir / "action_decoder.pt")
    with torch.autocast("cpu", dtype=torch.bfloat16):  # as the trainer runs the student in bf16
        losses = action_losses(student, decoder, input_ids=post_io["input_ids"],
                               attention_mask=post_io["attention_mask"], pixel_values=post_io["pixel_values"],
                               labels=post_io["labels"], actions=post_io["actions"])  # fmt: skip
    assert losses.pred_action.dtype == losses.l1.dtype == torch.float32
