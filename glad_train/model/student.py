"""The student of every preset is UniVLA (``glad_train.model.univla``): built from a config, or loaded.

- ``tiny``: UniVLA's layout at toy sizes for the CPU (DINOv2 and SigLIP towers of 32 and 48 channels, 2 blocks each,
  read at the first; a 2-block, 64-wide LLaMA; the tokenizer's vocabulary padded to a multiple of 64), so the tiny
  and the 7B students are the same code. ``--init-from`` a tiny checkpoint loads it instead.
- ``univla-7b``: UniVLA's release, ``--init-from`` its folder (or a GLaD checkpoint of it); never random.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from glad_train.errors import ConfigError
from glad_train.model.univla import CONFIG_FILE, IMAGE_SIZE, TOWER_OVERRIDES_KEY, UniVLA, build_univla, load_univla

__all__ = ["LLAMA2_7B_TEXT", "PAD_MULTIPLE", "TINY_TEXT", "TINY_TOWERS", "make_student", "tiny_config",
           "univla_config"]

PAD_MULTIPLE = 64  # UniVLA pads its vocabulary to a multiple of 64: LLaMA-2's 32000 + <PAD> + 16 <ACT_k> → 32064
TINY_TOWERS = ({"embed_dim": 32, "depth": 2, "num_heads": 2}, {"embed_dim": 48, "depth": 2, "num_heads": 3})
TINY_TEXT = {"model_type": "llama", "hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
             "num_attention_heads": 4, "num_key_value_heads": 4}
# LLaMA-2-7B as UniVLA-7B's config.json holds it.
LLAMA2_7B_TEXT = {"model_type": "llama", "hidden_size": 4096, "intermediate_size": 11008, "num_hidden_layers": 32,
                  "num_attention_heads": 32, "num_key_value_heads": 32, "max_position_embeddings": 4096,
                  "rms_norm_eps": 1e-5}


def univla_config(vocab_size: int, pad_token_id: int, text: Mapping[str, Any] = LLAMA2_7B_TEXT,
                  towers: Sequence[Mapping[str, int]] | None = None) -> dict[str, Any]:
    """A UniVLA ``config.json``: UniVLA's own fields, LLaMA ``text`` sizes, and tower overrides if any (``None``:
    the timm ids' DINOv2-L and SigLIP-SO400M, as released). The defaults are UniVLA-7B's layout.

    ``vocab_size``: the extended tokenizer's ids, padded here to a multiple of 64 as UniVLA pads.
    """
    padded = -(-vocab_size // PAD_MULTIPLE) * PAD_MULTIPLE
    config = {
        "model_type": "openvla",
        "vision_backbone_id": "dinosiglip-vit-so-224px",
        "use_fused_vision_backbone": True,
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        "timm_override_act_layers": [None, None],
        "image_sizes": [IMAGE_SIZE, IMAGE_SIZE],
        "image_resize_strategy": "resize-naive",
        "arch_specifier": "no-align+fused-gelu-mlp",
        "pad_to_multiple_of": PAD_MULTIPLE,
        "pad_token_id": pad_token_id,
        "text_config": dict(text) | {"vocab_size": padded, "pad_token_id": pad_token_id},
    }
    if towers is not None:
        config[TOWER_OVERRIDES_KEY] = [dict(tower) for tower in towers]
    return config


def tiny_config(vocab_size: int, pad_token_id: int) -> dict[str, Any]:
    """The tiny student's ``config.json``: UniVLA's own fields, with toy tower and LLaMA sizes."""
    return univla_config(vocab_size, pad_token_id, TINY_TEXT, TINY_TOWERS)


def make_student(preset: str, init_from: str | Path | None, vocab_size: int, pad_token_id: int,
                 layout_only: bool = False) -> UniVLA:
    """The preset's student, in float32 (the weights the optimiser updates; bf16 is autocast's business).

    ``vocab_size`` and ``pad_token_id`` are the extended tokenizer's: a loaded checkpoint must hold embeddings for
    every id and agree on ``<PAD>``, or the ``<ACT_k>`` tokens would index rows it never trained for them.
    ``layout_only``: build ``init_from``'s layout from its ``config.json`` on the meta device and read no weights,
    for a caller that loads them itself (a resumed run, from its sharded training state).
    """
    if init_from is not None and layout_only:
        with torch.device("meta"):
            student = build_univla(Path(init_from) / CONFIG_FILE)
    elif init_from is not None:
        student = load_univla(init_from, dtype=torch.float32)
    elif preset == "tiny":
        student = build_univla(tiny_config(vocab_size, pad_token_id))
    else:
        raise ConfigError(f"--preset {preset} starts from UniVLA's checkpoint: give --init-from DIR")
    rows = student.language_model.config.vocab_size
    if vocab_size > rows:
        raise ConfigError(f"{init_from}: the model embeds {rows} token ids, the tokenizer has {vocab_size}")
    pad = student.config.get("pad_token_id")
    if pad is not None and pad != pad_token_id:
        raise ConfigError(f"{init_from}: the model's <PAD> is id {pad}, the tokenizer's {pad_token_id}")
    return student
