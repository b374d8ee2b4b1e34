"""The latent action model equals UniVLA's own ``vq_encode``, and loads its checkpoint layout strictly and safely."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from featcache.errors import TeacherError, WeightsMismatchError
from featcache.teachers.lam import (
    DROPPED_PREFIXES,
    PRESETS,
    LAMConfig,
    LatentActionModel,
    LatentActions,
    load_lam,
)

RELEASED_PARAMETERS = 287_750_144  # all 600 tensors of lam-stage-2.ckpt, as the reference README gives them


@pytest.fixture(scope="module")
def tiny_dir(reference_dir) -> Path:
    return reference_dir / "lam_tiny_ref_a"


@pytest.fixture(scope="module")
def tiny_meta(tiny_dir) -> dict:
    return json.loads((tiny_dir / "lam_tiny_ref_a.json").read_text())


@pytest.fixture(scope="module")
def tiny_config(tiny_meta) -> LAMConfig:
    return LAMConfig.from_dict(tiny_meta["config"])


@pytest.fixture(scope="module")
def tiny_io(tiny_dir) -> dict[str, torch.Tensor]:
    return load_file(tiny_dir / "lam_tiny_ref_a.io.safetensors")


@pytest.fixture(scope="module")
def tiny_model(tiny_dir, tiny_config) -> LatentActionModel:
    return load_lam(tiny_dir / "lam_tiny_ref_a.ckpt", tiny_config)


@pytest.fixture(scope="module")
def tiny_actions(tiny_model, tiny_io) -> LatentActions:
    with torch.inference_mode():
        return tiny_model.vq_encode(tiny_io["frames_uint8"].float() / 255)


def _released_shapes(reference_dir) -> dict[str, tuple[int, ...]]:
    rows = [line.split("\t") for line in (reference_dir / "univla_lam_state_dict.tsv").read_text().splitlines()]
    return {key: tuple(int(n) for n in shape.split("x")) for key, shape in rows}


def _released_state_dict(reference_dir) -> dict[str, torch.Tensor]:
    return {key: torch.empty(shape, device="meta") for key, shape in _released_shapes(reference_dir).items()}


def relative_error(ours: torch.Tensor, reference: torch.Tensor) -> float:
    assert ours.shape == reference.shape
    return ((ours - reference).abs().max() / reference.abs().max()).item()


def test_config_reads_reference_json(tiny_config):
    assert tiny_config == LAMConfig(model_dim=64, latent_dim=16, enc_blocks=2, dec_blocks=1, num_heads=4, dino_depth=1)
    assert LAMConfig.from_dict(tiny_config.to_dict()) == tiny_config


def test_released_preset_has_univla_settings():
    assert PRESETS["univla-lam"].to_dict() == {
        "in_dim": 3,
        "model_dim": 768,
        "latent_dim": 128,
        "num_latents": 16,
        "patch_size": 14,
        "enc_blocks": 12,
        "dec_blocks": 12,
        "num_heads": 12,
        "dino_depth": 12,
    }


def test_config_rejects_unknown_fields():
    with pytest.raises(TeacherError, match=r"unknown LAM config field\(s\): dino_dpeth \(known: in_dim, model_dim"):
        LAMConfig.from_dict({"dino_dpeth": 1})


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"patch_size": 16}, "patch_size must be 14"),
        ({"model_dim": 100, "num_heads": 12}, r"model_dim \(100\) must be a multiple of num_heads \(12\)"),
        ({"enc_blocks": 0}, r"not a positive integer: enc_blocks \(0\)"),
        ({"latent_dim": "128"}, r"not a positive integer: latent_dim \('128'\)"),
    ],
)
def test_config_rejects_values_the_model_cannot_take(values, message):
    with pytest.raises(TeacherError, match=message):
        LAMConfig.from_dict(values)


def test_vq_encode_reproduces_univla(tiny_actions, tiny_io):
    assert relative_error(tiny_actions.patches, tiny_io["dino_patches"]) <= 1e-4
    assert relative_error(tiny_actions.emb, tiny_io["pre_vq"]) <= 1e-4
    assert tiny_actions.indices.dtype == torch.int64
    assert torch.equal(tiny_actions.indices, tiny_io["indices"])


def test_codes_are_not_decided_by_rounding(tiny_model, tiny_actions, tiny_meta):
    """The nearest code wins by the margin the reference states, far more than our vectors differ from its."""
    distances = torch.cdist(tiny_actions.emb, tiny_model.vq_action.codebook.weight).sort(dim=-1).values
    margin = ((distances[..., 1] - distances[..., 0]) / distances[..., 0]).min().item()
    assert margin == pytest.approx(tiny_meta["smallest_relative_margin_between_nearest_codes"], rel=1e-3)
    assert tiny_actions.indices.tolist() == tiny_meta["indices"]


def test_vq_encode_refuses_other_shapes(tiny_model):
    for shape in ([1, 3, 3, 224, 224], [1, 2, 3, 448, 448], [2, 3, 224, 224]):
        with pytest.raises(TeacherError, match=r"expected frame pairs \[B, 2, 3, 224, 224\]"):
            tiny_model.vq_encode(torch.zeros(shape))


def test_released_state_dict_is_loaded_or_explicitly_dropped(reference_dir):
    published = _released_shapes(reference_dir)
    assert len(published) == 600
    assert sum(math.prod(shape) for shape in published.values()) == RELEASED_PARAMETERS
    with torch.device("meta"):
        model = LatentActionModel(PRESETS["univla-lam"])
    ours = {"lam." + k: tuple(v.shape) for k, v in model.state_dict().items()}
    dropped = {k for k in published if k.startswith(DROPPED_PREFIXES)}
    assert {k: s for k, s in published.items() if k not in dropped} == ours
    assert all(prefix.startswith("lam.") and any(k.startswith(prefix) for k in dropped) for prefix in DROPPED_PREFIXES)
    assert (len(ours), len(dropped)) == (427, 173)
    kept_parameters = sum(p.numel() for p in model.parameters())
    dropped_parameters = sum(math.prod(published[k]) for k in dropped)
    assert kept_parameters + dropped_parameters == RELEASED_PARAMETERS
    assert sum(p.numel() for p in model.dino_encoder.parameters()) == 86_583_552  # dinov2_vitb14_reg


def test_released_checkpoint_loads_frozen_in_eval_mode(reference_dir):
    model = load_lam(_released_state_dict(reference_dir), PRESETS["univla-lam"])
    assert not model.training
    assert not any(p.requires_grad for p in model.parameters())


def test_dropped_tensors_may_be_absent(reference_dir):
    state = {k: v for k, v in _released_state_dict(reference_dir).items() if not k.startswith(DROPPED_PREFIXES)}
    model = load_lam(state, PRESETS["univla-lam"])
    loaded = {f"lam.{k}": tuple(v.shape) for k, v in model.state_dict().items()}
    assert loaded == {k: tuple(v.shape) for k, v in state.items()}  # every kept tensor, and nothing else, is used


def test_a_missing_tensor_is_refused_naming_it(reference_dir):
    state = _released_state_dict(reference_dir)
    del state["lam.encoder.transformer_blocks.3.temporal_attn.to_v.weight"]
    with pytest.raises(
        WeightsMismatchError, match=r"missing 1: lam\.encoder\.transformer_blocks\.3\.temporal_attn\.to_v\.weight$"
    ):
        load_lam(state, PRESETS["univla-lam"])


def test_an_unexpected_tensor_is_refused_naming_it(reference_dir):
    # What an encoder built with an output projection (UniVLA's default to_out=True) would add.
    state = _released_state_dict(reference_dir)
    state["lam.encoder.out.weight"] = torch.empty(128, 768, device="meta")
    with pytest.raises(WeightsMismatchError, match=r"unexpected 1: lam\.encoder\.out\.weight$"):
        load_lam(state, PRESETS["univla-lam"])


def test_a_misshaped_tensor_is_refused_naming_it(reference_dir):
    state = _released_state_dict(reference_dir)
    state["lam.vq_action.codebook.weight"] = torch.empty(32, 128, device="meta")
    with pytest.raises(WeightsMismatchError, match=r"mis-shaped 1: lam\.vq_action\.codebook\.weight \(checkpoint"):
        load_lam(state, PRESETS["univla-lam"])


def test_weights_for_another_config_are_refused(tiny_dir):
    with pytest.raises(WeightsMismatchError, match=r"does not fit the LAM config: missing \d+: .*; mis-shaped \d+: "):
        load_lam(tiny_dir / "lam_tiny_ref_a.ckpt", PRESETS["univla-lam"])


class _NotATensor:
    """Stands for the optimizer class a Lightning checkpoint's hyper-parameters may pickle."""


def test_a_checkpoint_needing_code_to_unpickle_is_refused(tmp_path):
    path = tmp_path / "unsafe.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"optimizer": _NotATensor}}, path)
    with pytest.raises(TeacherError, match="with weights_only=True"):
        load_lam(path, PRESETS["univla-lam"])


def test_a_file_without_state_dict_is_refused(tmp_path):
    path = tmp_path / "weights.pt"
    torch.save({"lam.action_latent": torch.zeros(1)}, path)
    with pytest.raises(WeightsMismatchError, match="holds no 'state_dict': not a Lightning checkpoint"):
        load_lam(path, PRESETS["univla-lam"])


def test_a_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(TeacherError, match=r"LAM checkpoint not found: .*nope\.ckpt"):
        load_lam(tmp_path / "nope.ckpt", PRESETS["univla-lam"])
