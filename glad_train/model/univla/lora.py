"""LoRA on UniVLA's module set as UniVLA post-trains it (through peft), and a LoRA state dict merged back."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from glad_train.errors import CheckpointError, ConfigError
from glad_train.model.univla.modules import UniVLA, freeze_unused_tail

__all__ = ["ADAPTER", "PEFT_PREFIX", "apply_lora", "load_adapter", "lora_targets", "split_lora_state"]

PEFT_PREFIX = "base_model.model."
ADAPTER = "default"  # peft's name of the one adapter


def lora_targets(model: nn.Module) -> list[str]:
    """The modules UniVLA's ``LoraConfig(target_modules="all-linear")`` puts LoRA on under its peft (0.11.1): every
    module whose last name is the last name of some ``nn.Linear``. That includes ``lm_head`` (peft subtracts the
    output embedding's full name from a set of last names, which removes nothing), both towers' ``patch_embed.proj``
    convolutions (their last name is a Linear's, ``proj``) and SigLIP's unused ``attn_pool``. Newer peft leaves
    ``lm_head`` and the convolutions out of ``all-linear``; naming the modules keeps UniVLA's set whatever peft."""
    linear_names = {name.rpartition(".")[2] for name, module in model.named_modules() if isinstance(module, nn.Linear)}
    return sorted(name for name, module in model.named_modules()
                  if name.rpartition(".")[2] in linear_names and isinstance(module, (nn.Linear, nn.Conv2d)))


def apply_lora(model: UniVLA, rank: int, alpha: int | None = None, dropout: float = 0.0) -> Any:
    """``model`` with LoRA on UniVLA's module set (:func:`lora_targets`), through peft, as UniVLA post-trains it:
    ``LoraConfig(r=rank, lora_alpha=min(rank, 16), lora_dropout=dropout, init_lora_weights="gaussian")`` (``alpha``
    overrides UniVLA's choice). Base weights frozen, and the LoRA of the towers' tails that never run (UniVLA's
    gets no gradient either); the returned ``PeftModel`` reads as the model (its attributes pass through)."""
    from peft import LoraConfig, get_peft_model

    if rank < 1:
        raise ConfigError(f"--lora-rank must be >= 1, got {rank}")
    config = LoraConfig(r=rank, lora_alpha=min(rank, 16) if alpha is None else alpha, lora_dropout=dropout,
                        target_modules=lora_targets(model), init_lora_weights="gaussian")  # fmt: skip
    wrapped = get_peft_model(model, config)
    for tower in (model.vision_backbone.featurizer, model.vision_backbone.fused_featurizer):
        freeze_unused_tail(tower)
    return wrapped



def split_lora_state(state: Mapping[str, torch.Tensor], scaling: float) -> tuple[dict[str, torch.Tensor],
                                                                                    dict[str, torch.Tensor]]:
    """A LoRA-wrapped student's state dict (``apply_lora``'s keys) as ``(merged, adapter)``: the student's own
    state dict with each LoRA merged into its weight (``W + scaling · B·A``, what peft's ``merge_and_unload``
    computes, for Linear and Conv2d), and the adapter's tensors under the names peft saves them with
    (``base_model.model.<module>.lora_A.weight``). Works on a gathered state dict, however the model was sharded."""
    merged: dict[str, torch.Tensor] = {}
    adapter: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        name = key.removeprefix(PEFT_PREFIX)
        for part in ("lora_A", "lora_B"):
            marker = f".{part}.{ADAPTER}."
            if marker in name:
                adapter[PEFT_PREFIX + name.replace(marker, f".{part}.")] = value
                break
        else:
            merged[name.replace(".base_layer.", ".")] = value
    for key in [k for k in adapter if k.endswith(".lora_A.weight")]:
        module = key.removeprefix(PEFT_PREFIX).removesuffix(".lora_A.weight")
        down, up = adapter[key].float(), adapter[f"{PEFT_PREFIX}{module}.lora_B.weight"].float()
        weight = merged[f"{module}.weight"]
        if weight.ndim == 4:  # a convolution: A is the kernel to rank channels, B a 1x1 back to the outputs
            delta = torch.einsum("or,rikl->oikl", up[:, :, 0, 0], down)
        else:
            delta = up @ down
        merged[f"{module}.weight"] = (weight.float() + scaling * delta).to(weight.dtype)
    return merged, adapter


def load_adapter(model: UniVLA, adapter: Path) -> Any:
    from peft import PeftModel

    if not (adapter / "adapter_config.json").is_file():
        raise CheckpointError(f"{adapter} holds no adapter_config.json: not a peft adapter folder")
    try:
        loaded = PeftModel.from_pretrained(model, str(adapter), is_trainable=True)
    except (OSError, ValueError, RuntimeError, KeyError) as err:
        raise CheckpointError(f"cannot load the adapter {adapter}: {' '.join(str(err).split())}") from None
    wrapped = {name.removeprefix(PEFT_PREFIX) for name, module in loaded.named_modules() if hasattr(module, "lora_A")}
    if not wrapped:
        raise CheckpointError(f"the adapter {adapter} put LoRA on no module of this model")
    return loaded

