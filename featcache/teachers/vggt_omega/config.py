"""VGGT-Ω's trunk configuration (facebookresearch/vggt-omega ``vggt_omega/models/aggregator.py``): a DINOv3 ViT/16
patch embedding, then frame blocks alternating with inter-frame blocks, some of which attend only across the camera
and register tokens ("register attention"). The defaults are the released VGGT-Omega-1B (both checkpoints, 256 and
512, share the trunk). Torch-free, so a checkpoint is checked against it from its header alone."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal

from featcache.errors import TeacherError
from featcache.teachers.common.shapes import block_shapes

__all__ = ["HEADS", "PREFIX", "DinoV3Config", "VGGTOmegaConfig"]

PREFIX = "aggregator."
# What the released checkpoints hold beyond the trunk (the 256 one its text-alignment head too): never needed for
# features, ignored by name.
HEADS = ("camera_head.", "dense_head.", "text_alignment_head.")

# DINOv3's RoPE also knows "min" and "separate" normalisation; VGGT-Ω uses "max" only, the one implemented.
RopeNormalizeCoords = Literal["max"]


@dataclass(frozen=True)
class DinoV3Config:
    """The DINOv3 ViT/16 that embeds pixels (ViT-L/16 in the released model): cls and storage tokens, RoPE, no
    absolute position embedding."""

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    n_storage_tokens: int = 4
    rope_base: float = 100
    rope_normalize_coords: RopeNormalizeCoords = "max"
    qk_norm: bool = False
    norm_eps: float = 1e-5

    @property
    def prefix_tokens(self) -> int:
        """cls, then the storage tokens, in front of the patches."""
        return 1 + self.n_storage_tokens


@dataclass(frozen=True)
class VGGTOmegaConfig:
    patch_size: int = 16
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 16
    register_attention_block_indices: tuple[int, ...] = (2, 6, 9, 14, 20)
    cached_layer_indices: tuple[int, ...] = (4, 11, 17, 23)
    rope_base: float = 100
    rope_normalize_coords: RopeNormalizeCoords = "max"
    qk_norm: bool = True
    norm_eps: float = 1e-5
    patch_embed: DinoV3Config = field(default_factory=DinoV3Config)

    def __post_init__(self) -> None:
        # JSON gives lists; frozen and hashable wants tuples.
        for name in ("register_attention_block_indices", "cached_layer_indices"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        problems = []
        if self.patch_embed.embed_dim != self.embed_dim:
            problems.append(f"patch_embed.embed_dim ({self.patch_embed.embed_dim}) must equal embed_dim "
                            f"({self.embed_dim})")  # fmt: skip
        for name, part in (("", self), ("patch_embed.", self.patch_embed)):
            # Each head's RoPE has one frequency per axis and quarter of its channels.
            if part.num_heads <= 0 or part.embed_dim % (4 * part.num_heads):
                problems.append(f"{name}embed_dim ({part.embed_dim}) must be a multiple of 4 x {name}num_heads "
                                f"({part.num_heads})")  # fmt: skip
            if part.rope_normalize_coords != "max":
                problems.append(f"{name}rope_normalize_coords must be 'max', got {part.rope_normalize_coords!r}")
        for name in ("register_attention_block_indices", "cached_layer_indices"):
            indices = getattr(self, name)
            if any(not 0 <= i < self.depth for i in indices) or list(indices) != sorted(set(indices)):
                problems.append(f"{name} {list(indices)} must be increasing block indices in [0, {self.depth})")
        if not self.cached_layer_indices:
            problems.append("cached_layer_indices must name at least one block")
        if problems:
            raise TeacherError("invalid VGGT-Omega config: " + "; ".join(problems))

    @property
    def patch_start_idx(self) -> int:
        """One camera token and the register tokens come before each frame's patch tokens (17)."""
        return 1 + self.num_register_tokens

    @property
    def feature_dim(self) -> int:
        """Channels of each cached output: frame-block and inter-frame-block tokens side by side."""
        return 2 * self.embed_dim

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        for name in ("register_attention_block_indices", "cached_layer_indices"):
            data[name] = list(data[name])
        return data

    def tensor_shapes(self) -> dict[str, tuple[int, ...]]:
        """Every trunk tensor of a released checkpoint (``aggregator.…``), buffers included, with its shape."""
        dim, vit = self.embed_dim, self.patch_embed
        shapes: dict[str, tuple[int, ...]] = {
            "camera_token": (1, 2, 1, dim),
            "register_token": (1, 2, self.num_register_tokens, dim),
            "rope_embed.periods": (dim // self.num_heads // 4,),
            "patch_embed.cls_token": (1, 1, vit.embed_dim),
            "patch_embed.storage_tokens": (1, vit.n_storage_tokens, vit.embed_dim),
            "patch_embed.mask_token": (1, vit.embed_dim),
            "patch_embed.patch_embed.proj.weight": (vit.embed_dim, 3, self.patch_size, self.patch_size),
            "patch_embed.patch_embed.proj.bias": (vit.embed_dim,),
            "patch_embed.rope_embed.periods": (vit.embed_dim // vit.num_heads // 4,),
            "patch_embed.norm.weight": (vit.embed_dim,),
            "patch_embed.norm.bias": (vit.embed_dim,),
        }
        blocks = [(f"patch_embed.blocks.{i}.", vit) for i in range(vit.depth)]
        blocks += [(f"{kind}.{i}.", self) for kind in ("frame_blocks", "inter_frame_blocks") for i in range(self.depth)]
        for prefix, part in blocks:
            head_dim = part.embed_dim // part.num_heads if part.qk_norm else None
            shapes |= block_shapes(prefix, part.embed_dim, part.mlp_ratio, head_dim)
            # DINOv3's LinearKMaskedBias: a buffer that zeroes the key third of the qkv bias.
            shapes[f"{prefix}attn.qkv.bias_mask"] = (3 * part.embed_dim,)
        return {PREFIX + key: shape for key, shape in shapes.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> VGGTOmegaConfig:
        """A config as the reference fixture's ``config`` gives it (``patch_embed`` an object)."""
        if not isinstance(data, dict):
            raise TeacherError("VGGT-Omega config must be an object")
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise TeacherError(f"unknown VGGT-Omega config field(s): {', '.join(unknown)}")
        values = dict(data)
        embed = values.pop("patch_embed", {})
        if not isinstance(embed, dict):
            raise TeacherError("VGGT-Omega config field patch_embed must be an object")
        embed_unknown = sorted(set(embed) - {f.name for f in fields(DinoV3Config)})
        if embed_unknown:
            names = ", ".join(f"patch_embed.{name}" for name in embed_unknown)
            raise TeacherError(f"unknown VGGT-Omega config field(s): {names}")
        try:
            return cls(**values, patch_embed=DinoV3Config(**embed))
        except TypeError as err:  # a list where a number belongs, and the like
            raise TeacherError(f"invalid VGGT-Omega config: {err}") from None
