"""The VGGT aggregator's configuration, as in the reference files and the published checkpoint."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, get_args

from featcache.errors import TeacherError
from featcache.teachers.base import read_config_json

__all__ = ["PRECISIONS", "PRESETS", "PatchEmbedConfig", "Precision", "TargetSpec", "VGGTConfig"]

# fp32: float32 weights and arithmetic (the CPU default; equal to the official model on the reference).
# bf16-autocast: float32 weights under torch.autocast(bfloat16), as the official README runs VGGT (the CUDA default).
# bf16: bfloat16 weights and activations, RoPE angles in float32 (half the weight memory, no per-pass weight casts).
# Part of a store's identity.
Precision = Literal["fp32", "bf16-autocast", "bf16"]
PRECISIONS: tuple[Precision, ...] = get_args(Precision)


@dataclass(frozen=True)
class PatchEmbedConfig:
    """The DINOv2-style ViT with registers that turns pixels into patch tokens."""

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0


@dataclass(frozen=True)
class VGGTConfig:
    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    rope_freq: float = 100
    qk_norm: bool = True
    patch_embed: PatchEmbedConfig = field(default_factory=PatchEmbedConfig)

    def __post_init__(self) -> None:
        problems = []
        if self.patch_embed.embed_dim != self.embed_dim:
            problems.append(
                f"patch_embed.embed_dim ({self.patch_embed.embed_dim}) must equal embed_dim ({self.embed_dim})"
            )
        for name, dim, heads in (
            ("", self.embed_dim, self.num_heads),
            ("patch_embed.", self.patch_embed.embed_dim, self.patch_embed.num_heads),
        ):
            if heads <= 0 or dim % heads:
                problems.append(f"{name}embed_dim ({dim}) must be a multiple of {name}num_heads ({heads})")
        if self.img_size % self.patch_size:
            problems.append(f"img_size ({self.img_size}) must be a multiple of patch_size ({self.patch_size})")
        if problems:
            raise TeacherError("invalid VGGT config: " + "; ".join(problems))

    @property
    def feature_dim(self) -> int:
        """Channels of each per-layer output: frame- and global-attention tokens side by side."""
        return 2 * self.embed_dim

    @property
    def patch_start_idx(self) -> int:
        """One camera token and the register tokens come before the patch tokens."""
        return 1 + self.num_register_tokens

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def tensor_shapes(self) -> dict[str, tuple[int, ...]]:
        """Every tensor of the aggregator as the published checkpoint names it (``aggregator.…``), with its shape:
        what a checkpoint must hold to fit, known without building the model (or importing torch)."""
        dim, vit = self.embed_dim, self.patch_embed
        side = self.img_size // self.patch_size
        shapes: dict[str, tuple[int, ...]] = {
            "camera_token": (1, 2, 1, dim),
            "register_token": (1, 2, self.num_register_tokens, dim),
            "patch_embed.cls_token": (1, 1, vit.embed_dim),
            "patch_embed.pos_embed": (1, 1 + side * side, vit.embed_dim),
            "patch_embed.register_tokens": (1, self.num_register_tokens, vit.embed_dim),
            "patch_embed.mask_token": (1, vit.embed_dim),
            "patch_embed.patch_embed.proj.weight": (vit.embed_dim, 3, self.patch_size, self.patch_size),
            "patch_embed.patch_embed.proj.bias": (vit.embed_dim,),
            "patch_embed.norm.weight": (vit.embed_dim,),
            "patch_embed.norm.bias": (vit.embed_dim,),
        }
        for i in range(vit.depth):
            shapes |= block_shapes(f"patch_embed.blocks.{i}.", vit.embed_dim, vit.mlp_ratio, None)
        for kind in ("frame_blocks", "global_blocks"):
            for i in range(self.depth):
                head_dim = dim // self.num_heads if self.qk_norm else None
                shapes |= block_shapes(f"{kind}.{i}.", dim, self.mlp_ratio, head_dim)
        return {f"aggregator.{key}": shape for key, shape in shapes.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> VGGTConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise TeacherError(f"unknown VGGT config field(s): {', '.join(unknown)}")
        values = dict(data)
        embed = values.pop("patch_embed", None)
        if isinstance(embed, dict):
            embed_known = {f.name for f in fields(PatchEmbedConfig)}
            embed_unknown = sorted(set(embed) - embed_known)
            if embed_unknown:
                raise TeacherError(f"unknown VGGT config field(s): patch_embed.{', patch_embed.'.join(embed_unknown)}")
            values["patch_embed"] = PatchEmbedConfig(**embed)
        elif embed is not None:
            raise TeacherError("VGGT config field patch_embed must be an object")
        return cls(**values)

    @classmethod
    def from_json(cls, path: str | Path) -> VGGTConfig:
        """Read a config file (``featcache.teachers.base.read_config_json``)."""
        data = read_config_json(path)
        try:
            return cls.from_dict(data)
        except TypeError as err:
            raise TeacherError(f"teacher config {path}: {err}") from None


def block_shapes(prefix: str, dim: int, mlp_ratio: float, qk_norm_dim: int | None) -> dict[str, tuple[int, ...]]:
    """A pre-norm transformer block with layer scale (``featcache.teachers.dinov2.Block``)."""
    hidden = int(dim * mlp_ratio)
    shapes = {
        "norm1.weight": (dim,), "norm1.bias": (dim,),
        "attn.qkv.weight": (3 * dim, dim), "attn.qkv.bias": (3 * dim,),
        "attn.proj.weight": (dim, dim), "attn.proj.bias": (dim,),
        "ls1.gamma": (dim,),
        "norm2.weight": (dim,), "norm2.bias": (dim,),
        "mlp.fc1.weight": (hidden, dim), "mlp.fc1.bias": (hidden,),
        "mlp.fc2.weight": (dim, hidden), "mlp.fc2.bias": (dim,),
        "ls2.gamma": (dim,),
    }  # fmt: skip
    if qk_norm_dim is not None:
        for norm in ("q_norm", "k_norm"):
            shapes |= {f"attn.{norm}.weight": (qk_norm_dim,), f"attn.{norm}.bias": (qk_norm_dim,)}
    return {prefix + key: shape for key, shape in shapes.items()}


PRESETS: dict[str, VGGTConfig] = {
    "vggt-1b": VGGTConfig(),
    # The reference's small shape: for demos and tests with --random-init, fast on a CPU.
    "vggt-tiny": VGGTConfig(embed_dim=64, depth=2, num_heads=2, patch_embed=PatchEmbedConfig(64, 2, 2, 4.0)),
}


@dataclass(frozen=True)
class TargetSpec:
    """Which features make a frame's target.

    ``layer``: index into the aggregator's per-layer outputs (-1 = last). ``grid``: the student's patch grid
    (rows, cols); Np = rows*cols. ``window``: frames fed together, ending at the target frame.
    """

    layer: int = -1
    grid: tuple[int, int] = (16, 16)
    window: int = 1

    def __post_init__(self) -> None:
        if self.window < 1:
            raise TeacherError(f"window must be >= 1, got {self.window}")
        if len(self.grid) != 2 or min(self.grid) < 1:
            raise TeacherError(f"grid must be two positive sizes, got {self.grid}")

    @property
    def num_patches(self) -> int:
        return self.grid[0] * self.grid[1]
