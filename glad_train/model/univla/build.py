"""UniVLA built from its ``config.json``, randomly initialised (on the meta device for the 7B's layout), and the
buffers no checkpoint holds."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from transformers import LlamaConfig, LlamaForCausalLM
from transformers.models.llama.modeling_llama import LlamaRotaryEmbedding

from glad_train.constants import IMAGE_SIZE
from glad_train.errors import ConfigError
from glad_train.model.univla.modules import FusedVisionBackbone, UniVLA, tower

__all__ = ["TOWER_OVERRIDES_KEY", "build_univla", "rebuild_buffers"]

# Tower sizes other than the timm ids' (the tiny preset, test fixtures) have no place in UniVLA's config.json; they
# are recorded under this extra key, which UniVLA's own config class keeps as an unused attribute.
TOWER_OVERRIDES_KEY = "timm_tower_overrides"


def _read_config(config: str | Path | Mapping[str, Any]) -> dict[str, Any]:
    if isinstance(config, Mapping):
        return json.loads(json.dumps(config))  # a deep copy that is also known to serialise back to config.json
    path = Path(config)
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ConfigError(f"cannot read the UniVLA config {path}: {err}") from err


def _tower_overrides(cfg: Mapping[str, Any], towers: Sequence[Mapping[str, int]] | None) -> list[dict[str, int]]:
    chosen = cfg.get(TOWER_OVERRIDES_KEY) if towers is None else towers
    if chosen is None:
        return [{}, {}]
    if len(chosen) != 2:
        raise ConfigError(f"towers overrides the DINOv2 and the SigLIP tower: two entries, got {len(chosen)}")
    return [dict(over) for over in chosen]


def build_univla(config: str | Path | Mapping[str, Any], towers: Sequence[Mapping[str, int]] | None = None) -> UniVLA:
    """UniVLA from its ``config.json`` (a path or its dict), randomly initialised, as UniVLA's constructor builds it.

    ``towers``: ``[dino, siglip]`` overrides of ``embed_dim``/``depth``/``num_heads`` for towers smaller than their
    timm model ids (the tiny preset, test fixtures); everything else of a tower is as its id defines it. Without
    ``towers``, the config's ``timm_tower_overrides`` apply, if any. Overrides in use are written into the model's
    config, so :func:`save_univla` → :func:`load_univla` needs no ``towers``. Build inside
    ``with torch.device("meta"):`` to get the 7B layout without allocating it.
    """
    cfg = _read_config(config)
    model_ids = cfg.get("timm_model_ids") or []
    if not cfg.get("use_fused_vision_backbone") or len(model_ids) != 2:
        raise ConfigError(f"only UniVLA's fused two-tower backbone is supported, got {cfg.get('vision_backbone_id')!r}")
    sizes = cfg.get("image_sizes", [IMAGE_SIZE, IMAGE_SIZE])
    if list(sizes) != [IMAGE_SIZE, IMAGE_SIZE]:
        raise ConfigError(f"UniVLA's towers read {IMAGE_SIZE} px images, the config asks for {sizes}")
    text = dict(cfg.get("text_config") or {})
    if text.get("model_type", "llama") != "llama":
        raise ConfigError(f"UniVLA's language model is LLaMA, the config names {text['model_type']!r}")
    act_layers = cfg.get("timm_override_act_layers") or [None, None]
    overrides = _tower_overrides(cfg, towers)
    cfg.pop(TOWER_OVERRIDES_KEY, None)
    if any(overrides):  # the config says what was built, so that it rebuilds the same
        cfg[TOWER_OVERRIDES_KEY] = overrides
    dino, siglip = (tower(model_id, IMAGE_SIZE, act, over)
                    for model_id, act, over in zip(model_ids, act_layers, overrides, strict=True))
    # UniVLA makes its text config with LlamaConfig(**text_config): absent fields take transformers' defaults.
    language_model = LlamaForCausalLM(LlamaConfig(**text))
    return UniVLA(cfg, FusedVisionBackbone(dino, siglip), language_model)


def rebuild_buffers(model: UniVLA, device: torch.device | str | None = None) -> None:
    """Make the model's non-persistent buffers (the rotary embedding's ``inv_freq``) for real on ``device``.

    No checkpoint holds them, so a model built on the meta device (or moved off it with ``to_empty``) has none.
    """
    lm = model.language_model
    lm.model.rotary_emb = LlamaRotaryEmbedding(config=lm.config).to(device)
