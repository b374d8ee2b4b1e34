"""UniVLA's Hugging Face folder: ``config.json`` and ``model.safetensors`` (or shards and their index), read strictly
by name and written as transformers writes them."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from featcache import listed
from glad_train.errors import CheckpointError
from glad_train.model.univla.build import build_univla, rebuild_buffers
from glad_train.model.univla.lora import load_adapter
from glad_train.model.univla.modules import UniVLA

__all__ = ["CONFIG_FILE", "INDEX_FILE", "SINGLE_FILE", "UNUSED_HEAD", "load_univla", "save_univla", "save_univla_state",
           "write_univla_config"]

CONFIG_FILE = "config.json"
SINGLE_FILE = "model.safetensors"
INDEX_FILE = "model.safetensors.index.json"
DEFAULT_MAX_SHARD_SIZE = 5_000_000_000  # bytes; what transformers' save_pretrained writes by default ("5GB")
UNUSED_HEAD = "vision_backbone.fused_featurizer.attn_pool."  # SigLIP's pooling head: in the release, never run


def _shard_files(folder: Path) -> dict[str, set[str]]:
    """Each safetensors file of the checkpoint, with the keys the index places in it (none for a single file)."""
    index = folder / INDEX_FILE
    if index.is_file():
        try:
            weight_map: dict[str, str] = json.loads(index.read_text())["weight_map"]
        except (OSError, ValueError, KeyError) as err:
            raise CheckpointError(f"cannot read {index}: {err}") from err
        files: dict[str, set[str]] = {}
        for key, file in weight_map.items():
            files.setdefault(file, set()).add(key)
        return files
    if (folder / SINGLE_FILE).is_file():
        return {SINGLE_FILE: set()}
    raise CheckpointError(f"{folder} holds neither {SINGLE_FILE} nor {INDEX_FILE}")


def _read_tensors(folder: Path, dtype: torch.dtype | None) -> dict[str, torch.Tensor]:
    """All tensors of a single-file or sharded checkpoint; a key the index names but its shard lacks is an error."""
    tensors: dict[str, torch.Tensor] = {}
    for file, indexed in _shard_files(folder).items():
        try:
            with safe_open(folder / file, framework="pt") as shard:
                keys = set(shard.keys())
                for key in keys:
                    tensor = shard.get_tensor(key)
                    tensors[key] = tensor if dtype is None else tensor.to(dtype)
        except (OSError, RuntimeError, SafetensorError) as err:  # a missing or truncated shard, or not safetensors
            raise CheckpointError(f"cannot read {folder / file}: {err}") from err
        absent = sorted(indexed - keys)
        if absent:
            raise CheckpointError(f"{INDEX_FILE} places {listed(absent)} in {file}, which lacks them")
    return tensors


def load_univla(folder: str | Path, towers: Sequence[Mapping[str, int]] | None = None,
                dtype: torch.dtype | None = None, adapter: str | Path | None = None) -> Any:
    """UniVLA from a Hugging Face folder (``config.json`` + ``model.safetensors`` or shards and their index).

    Strict, because a silently random tensor would ruin a run without a trace: every key of the model must be in
    the checkpoint with its shape, and nothing else may be; errors name the keys. The one exception is SigLIP's
    unused ``attn_pool`` head: loaded when present, zero-filled when absent. The model is built on the meta device
    and takes the checkpoint's tensors as they are (``dtype``: cast them, e.g. bf16 → fp32), so loading 7B
    allocates it once. ``towers`` as for :func:`build_univla` (a checkpoint that :func:`save_univla` wrote records
    its own). ``adapter``: a peft adapter folder (``adapter_config.json``, ``adapter_model.safetensors``) loaded
    onto the model, trainable: the ``PeftModel`` is returned.
    """
    folder = Path(folder)
    if not (folder / CONFIG_FILE).is_file():
        raise CheckpointError(f"{folder} holds no {CONFIG_FILE}: not a UniVLA checkpoint folder")
    with torch.device("meta"):
        model = build_univla(folder / CONFIG_FILE, towers)
    expected = {key: value.shape for key, value in model.state_dict().items()}
    state = _read_tensors(folder, dtype)
    missing = sorted(key for key in expected.keys() - state.keys() if not key.startswith(UNUSED_HEAD))
    if missing:
        raise CheckpointError(f"{folder}: the checkpoint lacks {listed(missing)}")
    unexpected = sorted(state.keys() - expected.keys())
    if unexpected:
        raise CheckpointError(f"{folder}: the checkpoint holds tensors this model does not have: "
                              f"{listed(unexpected)}")
    mismatched = sorted(f"{key} {tuple(state[key].shape)} (expected {tuple(shape)})"
                        for key, shape in expected.items() if key in state and state[key].shape != shape)
    if mismatched:
        raise CheckpointError(f"{folder}: tensors of another shape: {listed(mismatched)}")
    fill_dtype = dtype or next(iter(state.values())).dtype
    for key in expected.keys() - state.keys():
        state[key] = torch.zeros(expected[key], dtype=fill_dtype)
    model.load_state_dict(state, strict=True, assign=True)
    rebuild_buffers(model)
    return model if adapter is None else load_adapter(model, Path(adapter))


def _size(tensor: torch.Tensor) -> int:
    return tensor.numel() * tensor.element_size()


def save_univla(model: UniVLA, folder: str | Path, max_shard_size: int = DEFAULT_MAX_SHARD_SIZE) -> None:
    """Write ``model`` in UniVLA's Hugging Face layout, which :func:`load_univla` and UniVLA's own code read."""
    save_univla_state(model.config, model.state_dict(), folder, max_shard_size)


def write_univla_config(config: Mapping[str, Any], folder: str | Path) -> None:
    """``config.json`` alone: what :func:`build_univla` rebuilds the model's layout from."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / CONFIG_FILE).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")


def save_univla_state(config: Mapping[str, Any], state: Mapping[str, torch.Tensor], folder: str | Path,
                      max_shard_size: int = DEFAULT_MAX_SHARD_SIZE) -> None:
    """Write a UniVLA's ``config.json`` and its state dict ``state`` (UniVLA's keys) in UniVLA's Hugging Face layout.

    Tensors go in ``state``'s order into shards of at most ``max_shard_size`` bytes (a tensor larger than that gets
    a shard of its own), named and indexed as transformers does (``model-00001-of-00003.safetensors`` +
    ``model.safetensors.index.json``), or ``model.safetensors`` when one shard suffices. Refuses a folder that
    already holds a checkpoint, so shards of two saves cannot mix.
    """
    folder = Path(folder)
    if any(folder.glob("model*.safetensors*")):
        raise CheckpointError(f"{folder} already holds a checkpoint; save into a new folder")
    state = {key: value.detach().to("cpu").contiguous() for key, value in state.items()}
    shards: list[dict[str, torch.Tensor]] = [{}]
    used = 0
    for key, tensor in state.items():
        if shards[-1] and used + _size(tensor) > max_shard_size:
            shards.append({})
            used = 0
        shards[-1][key] = tensor
        used += _size(tensor)
    write_univla_config(config, folder)
    metadata = {"format": "pt"}  # transformers refuses safetensors files without it
    if len(shards) == 1:
        save_file(shards[0], folder / SINGLE_FILE, metadata=metadata)
        return
    weight_map: dict[str, str] = {}
    for number, shard in enumerate(shards, start=1):
        name = f"model-{number:05d}-of-{len(shards):05d}.safetensors"
        save_file(shard, folder / name, metadata=metadata)
        weight_map.update(dict.fromkeys(shard, name))
    index = {"metadata": {"total_size": sum(_size(tensor) for tensor in state.values())}, "weight_map": weight_map}
    (folder / INDEX_FILE).write_text(json.dumps(index, indent=2) + "\n")
