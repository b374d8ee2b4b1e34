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

The package holds one concern per module: ``modules`` (the towers, the projector, ``UniVLA``), ``build`` (from a
config), ``hf_io`` (the Hugging Face folder), ``lora`` (peft); frames are made ready in ``glad_train.model.preprocess``.
"""

from glad_train.constants import IGNORE_INDEX, IMAGE_SIZE, IMAGE_START, PATCH_GRID
from glad_train.model.preprocess import pixel_values, resize_frame
from glad_train.model.univla.build import TOWER_OVERRIDES_KEY, build_univla, rebuild_buffers
from glad_train.model.univla.hf_io import (
    CONFIG_FILE,
    UNUSED_HEAD,
    load_univla,
    save_univla,
    save_univla_state,
    write_univla_config,
)
from glad_train.model.univla.lora import apply_lora, lora_targets, split_lora_state
from glad_train.model.univla.modules import UniVLA, UniVLAOutput

__all__ = [
    "CONFIG_FILE",
    "IGNORE_INDEX",
    "IMAGE_SIZE",
    "IMAGE_START",
    "PATCH_GRID",
    "TOWER_OVERRIDES_KEY",
    "UNUSED_HEAD",
    "UniVLA",
    "UniVLAOutput",
    "apply_lora",
    "build_univla",
    "load_univla",
    "lora_targets",
    "pixel_values",
    "rebuild_buffers",
    "resize_frame",
    "save_univla",
    "save_univla_state",
    "split_lora_state",
    "write_univla_config",
]
