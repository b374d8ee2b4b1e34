"""The GLaD model over the UniVLA student: which states are aligned, and the loss."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from glad_train.data import load_tokenizer, sample_ids
from glad_train.errors import ConfigError
from glad_train.model import (
    IGNORE_INDEX,
    TINY_TOWERS,
    GladModel,
    UniVLA,
    distill_loss,
    make_student,
    pixel_values,
)

NP = 256
TEACHER_DIM = 8


@pytest.fixture(scope="module")
def student() -> UniVLA:
    tok = load_tokenizer(None)
    torch.manual_seed(0)
    return make_student("tiny", None, tok.size, tok.pad_id).eval()


def _batch(batch: int = 2) -> dict[str, torch.Tensor]:
    tok = load_tokenizer(None)
    g = torch.Generator().manual_seed(0)
    rows = [sample_ids(tok.prompt_ids(f"task {i}"), list(tok.act_ids[i : i + 4]), tok.eos_id) for i in range(batch)]
    return {
        "pixels": torch.randint(0, 256, (batch, 3, 224, 224), dtype=torch.uint8, generator=g),
        "input_ids": torch.tensor([ids for ids, _ in rows]),
        "attention_mask": torch.ones(batch, len(rows[0][0]), dtype=torch.int64),
        "labels": torch.tensor([labels for _, labels in rows]),
        "targets": torch.randn(batch, NP, TEACHER_DIM, generator=g),
    }


def test_tiny_preset_is_univla_at_toy_sizes(student):
    assert type(student) is UniVLA and student.num_patches == NP and student.image_positions == slice(1, 1 + NP)
    llm = student.language_model.config
    assert (llm.vocab_size, llm.pad_token_id, llm.hidden_size, llm.num_hidden_layers) == (576, 515, 64, 2)
    towers = student.vision_backbone.featurizer, student.vision_backbone.fused_featurizer
    assert [(t.embed_dim, len(t.blocks)) for t in towers] == [(o["embed_dim"], o["depth"]) for o in TINY_TOWERS]
    assert student.config["timm_tower_overrides"] == [dict(o) for o in TINY_TOWERS]


def _aligned(model: GladModel, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    seen = []
    hook = model.align.register_forward_pre_hook(lambda module, args: seen.append(args[0]))
    try:
        with torch.no_grad():
            model(**batch)
    finally:
        hook.remove()
    return seen[0]


@pytest.mark.parametrize("align_layer", [None, 1])
def test_aligned_states_are_hidden_states_k_at_the_image_tokens(student, align_layer):
    batch = _batch()
    model = GladModel(student, TEACHER_DIM, align_layer=align_layer)
    captured = {}
    hooks = [student.language_model.model.layers[0].register_forward_hook(
                 lambda m, a, out: captured.setdefault("block1", out[0] if isinstance(out, tuple) else out)),
             student.language_model.model.norm.register_forward_hook(lambda m, a, out: captured.setdefault("norm", out))]
    try:
        aligned = _aligned(model, batch)
    finally:
        for hook in hooks:
            hook.remove()
    with torch.no_grad():
        out = student(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"],
                      pixel_values=pixel_values(batch["pixels"]), output_hidden_states=True)
    k = 2 if align_layer is None else align_layer
    assert model.align_layer == k and len(out.hidden_states) == 3
    assert torch.equal(aligned, out.hidden_states[k][:, 1 : 1 + NP])
    # The default is the last entry, after the final RMSNorm; --align-layer 1 is block 1's output, before any norm.
    assert torch.equal(aligned, (captured["norm"] if align_layer is None else captured["block1"])[:, 1 : 1 + NP])
    for wrong in (slice(0, NP), slice(2, NP + 2)):  # an off-by-one either way gathers other states
        assert not torch.allclose(aligned, out.hidden_states[k][:, wrong])
    assert torch.equal(out.hidden_states[0][:, 1 : 1 + NP], out.projector_features)  # the image tokens follow BOS


def test_glad_loss_is_univlas_ce_plus_weighted_distill(student):
    batch = _batch()
    model = GladModel(student, TEACHER_DIM, distill_weight=0.5)
    with torch.no_grad():
        out = model(**batch)
        logits = student(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"],
                         pixel_values=pixel_values(batch["pixels"])).logits
    # CE on the last five input tokens (four ACT tokens and </s>), each predicted from the position before it.
    predicting = logits[:, -6:-1].reshape(-1, logits.shape[-1])
    assert torch.allclose(out.action_ce, F.cross_entropy(predicting, batch["input_ids"][:, -5:].reshape(-1)))
    assert (batch["labels"][:, :-5] == IGNORE_INDEX).all()
    assert torch.allclose(out.loss, out.action_ce + 0.5 * out.distill)
    accuracy = (predicting.argmax(-1) == batch["input_ids"][:, -5:].reshape(-1)).float().mean()
    assert out.action_accuracy == accuracy
    a, b = torch.randn(3, 4, 5), torch.randn(3, 4, 5)
    assert torch.allclose(distill_loss(a, b, "mse"), ((a - b) ** 2).mean())
    assert torch.allclose(distill_loss(a, a * 3, "cosine"), torch.tensor(0.0), atol=1e-6)


def test_align_layer_out_of_range_is_refused(student):
    with pytest.raises(ConfigError, match=r"--align-layer must be in 1\.\.2"):
        GladModel(student, TEACHER_DIM, align_layer=3)


def test_a_checkpoint_without_embeddings_for_the_tokenizer_is_refused(tmp_path, student):
    from glad_train.model import save_univla

    save_univla(student, tmp_path / "tiny")
    with pytest.raises(ConfigError, match="embeds 576 token ids, the tokenizer has 600"):
        make_student("tiny", tmp_path / "tiny", 600, 515)
    with pytest.raises(ConfigError, match="<PAD> is id 515, the tokenizer's 32000"):
        make_student("tiny", tmp_path / "tiny", 532, 32000)
