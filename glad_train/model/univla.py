"""UniVLA's VLA, rebuilt so that GLaD can start from the released ``qwbu/univla-7b`` checkpoint and save back to it.

The module reproduces ``OpenVLAForActionPrediction`` of UniVLA (``prismatic/extern/hf/modeling_prismatic.py``) for
its only released layout, ``dinosiglip-vit-so-224px`` + ``llama2-7b-pure``:

- two timm towers read at their *second-to-last* block, patch tokens only, no final norm, fused on channels:
  ``vit_large_patch14_reg4_dinov2.lvd142m`` (1024) ⊕ ``vit_so400m_patch14_siglip_224`` (1152) = 2176;
- the fused projector ``fc1`` (2176 → 8704), GELU, ``fc2`` (→ 4096), GELU, ``fc3`` (→ 4096);
- LLaMA-2-7B (transformers ``LlamaForCausalLM``, vocabulary padded to 32064), fed ``[BOS, 256 image tokens, rest]``.

The module names are UniVLA's (``vision_backbone.featurizer``, ``vision_backbone.fused_featurizer``, ``projector``,
``language_model``), so state-dict keys are the release's and no key mapping is needed either way. The towers' last
block, final norm and SigLIP's ``attn_pool`` head are kept only for that reason: the forward pass never reaches them,
so they are frozen (no gradient would ever arrive; DDP then needs no search for unused parameters).

Needs ``timm>=1.0.21``: ``forward_intermediates`` with ``stop_early`` (so the unused last block is not even run),
and towers that can be built on the meta device (earlier versions call ``.item()`` on a drop-path schedule there).
Parity with UniVLA's own outputs (made with timm 0.9.16, transformers 4.40.1) is checked by
``tests/train/test_univla.py``; timm 1.0.21 and 1.0.31 with transformers 5.24 reproduce them bit for bit on CPU.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import timm
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from timm.models.vision_transformer import LayerScale, VisionTransformer
from torch import nn
from transformers import LlamaConfig, LlamaForCausalLM
from transformers.modeling_outputs import ModelOutput
from transformers.models.llama.modeling_llama import LlamaRotaryEmbedding

from featcache import resize_lanczos
from glad_train.errors import CheckpointError, ConfigError

__all__ = [
    "IGNORE_INDEX",
    "IMAGE_SIZE",
    "IMAGE_START",
    "PATCH_GRID",
    "TOWER_OVERRIDES_KEY",
    "UNUSED_HEAD",
    "FusedProjector",
    "FusedVisionBackbone",
    "UniVLA",
    "UniVLAOutput",
    "build_univla",
    "load_univla",
    "pixel_values",
    "rebuild_buffers",
    "resize_frame",
    "save_univla",
    "save_univla_state",
    "write_univla_config",
]

IGNORE_INDEX = -100  # the label of the image positions: cross-entropy skips them
IMAGE_SIZE = 224
IMAGE_START = 1  # the image tokens sit right after BOS
PATCH_GRID = (16, 16)  # 224 px through the towers' 14 px patches (timm's ids fix the patch size; overrides cannot)
IMAGENET_MEAN = (0.485, 0.456, 0.406)  # DINOv2's normalisation
IMAGENET_STD = (0.229, 0.224, 0.225)
SIGLIP_MEAN = SIGLIP_STD = (0.5, 0.5, 0.5)
# Tower sizes other than the timm ids' (the tiny preset, test fixtures) have no place in UniVLA's config.json; they
# are recorded under this extra key, which UniVLA's own config class keeps as an unused attribute.
TOWER_OVERRIDES_KEY = "timm_tower_overrides"
CONFIG_FILE = "config.json"
SINGLE_FILE = "model.safetensors"
INDEX_FILE = "model.safetensors.index.json"
DEFAULT_MAX_SHARD_SIZE = 5_000_000_000  # bytes; what transformers' save_pretrained writes by default ("5GB")
TOWER_OVERRIDES = frozenset({"embed_dim", "depth", "num_heads"})
UNUSED_HEAD = "vision_backbone.fused_featurizer.attn_pool."  # SigLIP's pooling head: in the release, never run
_SHOWN = 10  # names listed in an error message before "… and N more"


class ScaleFactor(nn.Module):
    """timm's ``LayerScale`` with its parameter named ``scale_factor``, as UniVLA patches it.

    transformers' loaders rename any parameter called ``gamma`` (to ``weight``), so UniVLA renamed DINOv2's
    LayerScale parameter; the released checkpoint therefore holds ``blocks.<i>.ls1.scale_factor``.
    """

    def __init__(self, gamma: nn.Parameter) -> None:
        super().__init__()
        self.scale_factor = gamma

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale_factor


def _tower(model_id: str, image_size: int, act_layer: str | None, overrides: Mapping[str, int]) -> VisionTransformer:
    """A timm tower as UniVLA creates it, with its LayerScales renamed and its unused tail frozen."""
    unknown = set(overrides) - TOWER_OVERRIDES
    if unknown:
        raise ConfigError(f"tower overrides may set {sorted(TOWER_OVERRIDES)}, not {sorted(unknown)}")
    tower = timm.create_model(model_id, pretrained=False, num_classes=0, img_size=image_size, act_layer=act_layer,
                              **overrides)
    for name, module in list(tower.named_modules()):
        if isinstance(module, LayerScale):
            parent, _, child = name.rpartition(".")
            setattr(tower.get_submodule(parent), child, ScaleFactor(module.gamma))
    _freeze_unused_tail(tower)
    return tower


def _freeze_unused_tail(tower: VisionTransformer) -> None:
    """UniVLA reads each tower's second-to-last block: its last block, final norm and pooling head never run, so no
    gradient ever reaches them (or the LoRA put on them)."""
    for module in [tower.blocks[-1], tower.norm] + ([tower.attn_pool] if tower.attn_pool is not None else []):
        module.requires_grad_(False)


def _patches(tower: VisionTransformer, images: torch.Tensor) -> torch.Tensor:
    """The second-to-last block's patch tokens (prefix tokens dropped, no norm): Prismatic's featurizer output."""
    (patches,) = tower.forward_intermediates(images, indices=[len(tower.blocks) - 2], norm=False, stop_early=True,
                                             output_fmt="NLC", intermediates_only=True)
    return patches


class FusedVisionBackbone(nn.Module):
    """DINOv2 on channels 0..2 of ``pixel_values``, SigLIP on 3..5, their patch features concatenated (1024 + 1152)."""

    def __init__(self, featurizer: VisionTransformer, fused_featurizer: VisionTransformer) -> None:
        super().__init__()
        self.featurizer = featurizer
        self.fused_featurizer = fused_featurizer
        self.embed_dim = featurizer.embed_dim + fused_featurizer.embed_dim

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """``[B, 6, 224, 224]`` → ``[B, 256, 2176]``, patches row-major."""
        dino, siglip = torch.split(pixel_values, [3, 3], dim=1)
        return torch.cat([_patches(self.featurizer, dino), _patches(self.fused_featurizer, siglip)], dim=2)


class FusedProjector(nn.Module):
    """UniVLA's ``fused-gelu-mlp``: widen to 4x the vision width, then two layers at the LLM's width."""

    def __init__(self, vision_dim: int, llm_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(vision_dim, 4 * vision_dim)
        self.fc2 = nn.Linear(4 * vision_dim, llm_dim)
        self.fc3 = nn.Linear(llm_dim, llm_dim)
        self.act_fn1 = nn.GELU()
        self.act_fn2 = nn.GELU()

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        return self.fc3(self.act_fn2(self.fc2(self.act_fn1(self.fc1(patches)))))


@dataclass
class UniVLAOutput(ModelOutput):
    """What UniVLA's forward returns (``PrismaticCausalLMOutputWithPast``), without the unused cache and attentions.

    ``hidden_states`` follow transformers: the embeddings, then each block's output, the last after the final norm;
    each is ``[B, 1 + 256 + T - 1, hidden]`` with the image tokens at ``UniVLA.image_positions``.
    """

    loss: torch.Tensor | None = None
    logits: torch.Tensor | None = None
    hidden_states: tuple[torch.Tensor, ...] | None = None
    projector_features: torch.Tensor | None = None


class UniVLA(nn.Module):
    """UniVLA-7B's modules under UniVLA's names; ``config`` is the UniVLA ``config.json`` it was built from (with
    the tower overrides it was built with, if any)."""

    def __init__(self, config: dict[str, Any], vision_backbone: FusedVisionBackbone, language_model: LlamaForCausalLM
                 ) -> None:
        super().__init__()
        self.config = config
        self.vision_backbone = vision_backbone
        self.projector = FusedProjector(vision_backbone.embed_dim, language_model.config.hidden_size)
        self.language_model = language_model
        self.num_patches: int = vision_backbone.featurizer.patch_embed.num_patches

    @property
    def image_positions(self) -> slice:
        """Where the image tokens sit in the LLM's sequence (and in every ``hidden_states`` entry): 1..256."""
        return slice(IMAGE_START, IMAGE_START + self.num_patches)

    def patch_features(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """The towers' fused patch features ``[B, 256, 1024 + 1152]``: the projector's input."""
        vision_dtype = self.vision_backbone.featurizer.patch_embed.proj.weight.dtype
        return self.vision_backbone(pixel_values.to(vision_dtype))

    def forward(self, input_ids: torch.Tensor, *, pixel_values: torch.Tensor | None = None,
                attention_mask: torch.Tensor | None = None, labels: torch.Tensor | None = None,
                output_hidden_states: bool = False, patches: torch.Tensor | None = None) -> UniVLAOutput:
        """UniVLA's multimodal forward: the projected patches go right after BOS; their labels are ``IGNORE_INDEX``.

        ``input_ids`` (``[B, T]``) start with BOS; ``pixel_values`` are what :func:`pixel_values` makes (cast here
        to the towers' dtype), or ``patches`` the projector's input already (``patch_features``, changed: early
        fusion). ``logits`` cover the whole ``1 + 256 + T - 1`` sequence.
        """
        features = self.projector(self.patch_features(pixel_values) if patches is None else patches)
        tokens = self.language_model.get_input_embeddings()(input_ids)
        embeds = torch.cat([tokens[:, :IMAGE_START], features.to(tokens.dtype), tokens[:, IMAGE_START:]], dim=1)
        image_shape = features.shape[:2]
        mask = None
        if attention_mask is not None:
            mask = torch.cat([attention_mask[:, :IMAGE_START], attention_mask.new_ones(image_shape),
                              attention_mask[:, IMAGE_START:]], dim=1)
        targets = None
        if labels is not None:
            targets = torch.cat([labels[:, :IMAGE_START], labels.new_full(image_shape, IGNORE_INDEX),
                                 labels[:, IMAGE_START:]], dim=1)
        out = self.language_model(inputs_embeds=embeds, attention_mask=mask, labels=targets, use_cache=False,
                                  output_hidden_states=output_hidden_states)
        return UniVLAOutput(loss=out.loss, logits=out.logits, hidden_states=out.hidden_states,
                            projector_features=features)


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
    dino, siglip = (_tower(model_id, IMAGE_SIZE, act, over)
                    for model_id, act, over in zip(model_ids, act_layers, overrides, strict=True))
    # UniVLA makes its text config with LlamaConfig(**text_config): absent fields take transformers' defaults.
    language_model = LlamaForCausalLM(LlamaConfig(**text))
    return UniVLA(cfg, FusedVisionBackbone(dino, siglip), language_model)


def _listing(names: Sequence[str]) -> str:
    shown = ", ".join(names[:_SHOWN])
    return shown + (f" … and {len(names) - _SHOWN} more" if len(names) > _SHOWN else "")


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
        except (OSError, RuntimeError) as err:  # a missing or truncated shard, or not safetensors
            raise CheckpointError(f"cannot read {folder / file}: {err}") from err
        absent = sorted(indexed - keys)
        if absent:
            raise CheckpointError(f"{INDEX_FILE} places {_listing(absent)} in {file}, which lacks them")
    return tensors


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
        _freeze_unused_tail(tower)
    return wrapped


PEFT_PREFIX = "base_model.model."
ADAPTER = "default"  # peft's name of the one adapter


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


def _load_adapter(model: UniVLA, adapter: Path) -> Any:
    from peft import PeftModel

    if not (adapter / "adapter_config.json").is_file():
        raise CheckpointError(f"{adapter} holds no adapter_config.json: not a peft adapter folder")
    try:
        loaded = PeftModel.from_pretrained(model, str(adapter), is_trainable=True)
    except (OSError, ValueError, RuntimeError, KeyError) as err:
        raise CheckpointError(f"cannot load the adapter {adapter}: {' '.join(str(err).split())}") from None
    wrapped = {name.removeprefix("base_model.model.") for name, module in loaded.named_modules() if hasattr(module, "lora_A")}
    if not wrapped:
        raise CheckpointError(f"the adapter {adapter} put LoRA on no module of this model")
    return loaded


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
        raise CheckpointError(f"{folder}: the checkpoint lacks {_listing(missing)}")
    unexpected = sorted(state.keys() - expected.keys())
    if unexpected:
        raise CheckpointError(f"{folder}: the checkpoint holds tensors this model does not have: "
                              f"{_listing(unexpected)}")
    mismatched = sorted(f"{key} {tuple(state[key].shape)} (expected {tuple(shape)})"
                        for key, shape in expected.items() if key in state and state[key].shape != shape)
    if mismatched:
        raise CheckpointError(f"{folder}: tensors of another shape: {_listing(mismatched)}")
    fill_dtype = dtype or next(iter(state.values())).dtype
    for key in expected.keys() - state.keys():
        state[key] = torch.zeros(expected[key], dtype=fill_dtype)
    model.load_state_dict(state, strict=True, assign=True)
    rebuild_buffers(model)
    return model if adapter is None else _load_adapter(model, Path(adapter))


def rebuild_buffers(model: UniVLA, device: torch.device | str | None = None) -> None:
    """Make the model's non-persistent buffers (the rotary embedding's ``inv_freq``) for real on ``device``.

    No checkpoint holds them, so a model built on the meta device (or moved off it with ``to_empty``) has none.
    """
    lm = model.language_model
    lm.model.rotary_emb = LlamaRotaryEmbedding(config=lm.config).to(device)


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


def resize_frame(frame: np.ndarray) -> np.ndarray:
    """One ``[H, W, 3]`` uint8 frame to 224x224 with Pillow's LANCZOS (a=3, antialiased), aspect ratio ignored
    (``resize-naive``); how far that is from UniVLA's TensorFlow resize: see :func:`pixel_values`."""
    return resize_lanczos(frame, IMAGE_SIZE)


def _resize(images: torch.Tensor) -> torch.Tensor:
    frames = [resize_frame(frame.permute(1, 2, 0).numpy()) for frame in images.cpu()]
    return torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).to(images.device)


def _normalise(unit: torch.Tensor, mean: tuple[float, ...], std: tuple[float, ...]) -> torch.Tensor:
    """torchvision's ``normalize``: ``(x - mean) / std`` per channel, in float32."""
    view = (1, 3, 1, 1)
    return (unit - torch.tensor(mean, device=unit.device).view(view)) / torch.tensor(std, device=unit.device).view(view)


def pixel_values(images: torch.Tensor) -> torch.Tensor:
    """uint8 ``[B, 3, H, W]`` RGB → ``[B, 6, 224, 224]`` float32, as UniVLA's ``PrismaticImageProcessor`` makes them.

    /255, then ImageNet's mean and std for DINOv2 (channels 0..2) and mean 0.5, std 0.5 for SigLIP (3..5), in
    torchvision's ``to_tensor`` + ``normalize`` order, so 224x224 frames give UniVLA's values bit for bit.

    Frames of another size are first resized to 224x224 with Pillow's LANCZOS (a=3, antialiased). UniVLA's RLDS
    pipeline does that resize with TensorFlow's ``lanczos3`` (antialias, in float, then rounded to uint8); Pillow is
    the nearest filter available without TensorFlow. Against a float64 model of TF's kernel (256x256, 480x640,
    360x640 and 128x160 synthetic frames with hard edges and noise) Pillow differs by 1 level on 15-21 % of the
    values, by more on under 0.05 %, at most 16 levels: Pillow rounds and clips to uint8 between its horizontal and
    vertical pass, which cuts Lanczos' overshoot at hard edges.
    """
    if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"expected uint8 [B, 3, H, W] images, got {images.dtype} {tuple(images.shape)}")
    if images.shape[-2:] != (IMAGE_SIZE, IMAGE_SIZE):
        images = _resize(images)
    unit = images.float().div(255)
    return torch.cat([_normalise(unit, IMAGENET_MEAN, IMAGENET_STD), _normalise(unit, SIGLIP_MEAN, SIGLIP_STD)], dim=1)
