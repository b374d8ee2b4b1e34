"""UniVLA's modules under UniVLA's names: the two timm towers fused on channels, the fused projector, and the VLA
that puts the projected patches after BOS in LLaMA's sequence."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import timm
import torch
from timm.models.vision_transformer import LayerScale, VisionTransformer
from torch import nn
from transformers import LlamaForCausalLM
from transformers.modeling_outputs import ModelOutput

from glad_train.constants import IGNORE_INDEX, IMAGE_START
from glad_train.errors import ConfigError

__all__ = ["TOWER_OVERRIDES", "FusedProjector", "FusedVisionBackbone", "UniVLA", "UniVLAOutput", "freeze_unused_tail",
           "tower"]

TOWER_OVERRIDES = frozenset({"embed_dim", "depth", "num_heads"})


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


def tower(model_id: str, image_size: int, act_layer: str | None, overrides: Mapping[str, int]) -> VisionTransformer:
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
    freeze_unused_tail(tower)
    return tower


def freeze_unused_tail(tower: VisionTransformer) -> None:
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
