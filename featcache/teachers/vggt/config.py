"""The VGGT aggregator's configuration, as in the reference files and the published checkpoint."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from featcache.crop import crop_size
from featcache.errors import TeacherError
from featcache.teachers.base import read_config_json
from featcache.teachers.common.fit import TrunkKeys
from featcache.teachers.common.shapes import block_shapes

__all__ = ["CHECKPOINT_KEYS", "PRESETS", "PatchEmbedConfig", "VGGTConfig", "check_weights", "patch_grid"]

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


PRESETS: dict[str, VGGTConfig] = {
    "vggt-1b": VGGTConfig(),
    # The reference's small shape: for demos and tests with --random-init, fast on a CPU.
    "vggt-tiny": VGGTConfig(embed_dim=64, depth=2, num_heads=2, patch_embed=PatchEmbedConfig(64, 2, 2, 4.0)),
}


# The published checkpoint holds the aggregator under "aggregator."; its heads (camera, depth, points, tracks) are
# ignored.
CHECKPOINT_KEYS = TrunkKeys("VGGT", "aggregator.", lambda key: key.startswith("aggregator."), strip="aggregator.")
check_weights = CHECKPOINT_KEYS.check_file


def patch_grid(config: VGGTConfig, frame_hw: tuple[int, int]) -> tuple[int, int]:
    """(rows, cols) of patches the teacher sees in a ``frame_hw`` (height, width) frame, after VGGT's crop to
    518 wide (``crop_size``): 37x37 for a square frame, 28x37 for 480x640."""
    height, width = crop_size(*frame_hw)
    patch = config.patch_size
    if height % patch or width % patch:
        raise TeacherError(f"the {height}x{width} crop of a {frame_hw[0]}x{frame_hw[1]} frame is not a whole number "
                           f"of the teacher's {patch}-pixel patches")
    return height // patch, width // patch
