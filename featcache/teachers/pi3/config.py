"""Pi3's trunk configuration (yyfz/Pi3 ``pi3/models/pi3.py``): a DINOv2 ViT encoder with registers, then register
tokens and alternating frame-wise and global ``BlockRope`` decoder blocks. Torch-free."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from featcache.errors import TeacherError
from featcache.teachers.base import read_config_json
from featcache.teachers.common.fit import TrunkKeys
from featcache.teachers.common.shapes import block_shapes

__all__ = ["CHECKPOINT_KEYS", "HEADS", "PRESETS", "Pi3Config", "Pi3DecoderConfig", "Pi3EncoderConfig"]


@dataclass(frozen=True)
class Pi3EncoderConfig:
    """DINOv2 ViT with registers (``dinov2_vitl14_reg``): trained at 518 px, position embedding resized per input."""

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    patch_size: int = 14
    num_register_tokens: int = 4
    mlp_ratio: float = 4.0
    img_size: int = 518


@dataclass(frozen=True)
class Pi3DecoderConfig:
    embed_dim: int = 1024
    depth: int = 36  # blocks, frame-wise (even) and global (odd) in turn
    num_heads: int = 16
    mlp_ratio: float = 4.0
    rope_freq: float = 100
    num_register_tokens: int = 5
    qk_norm: bool = True
    layer_scale_init: float = 0.01


@dataclass(frozen=True)
class Pi3Config:
    encoder: Pi3EncoderConfig = field(default_factory=Pi3EncoderConfig)
    decoder: Pi3DecoderConfig = field(default_factory=Pi3DecoderConfig)

    def __post_init__(self) -> None:
        problems = []
        if self.encoder.embed_dim != self.decoder.embed_dim:  # upstream feeds the encoder's tokens straight in
            problems.append(f"decoder.embed_dim ({self.decoder.embed_dim}) must equal encoder.embed_dim "
                            f"({self.encoder.embed_dim})")  # fmt: skip
        for name, part in (("encoder", self.encoder), ("decoder", self.decoder)):
            if part.num_heads <= 0 or part.embed_dim % part.num_heads:
                problems.append(f"{name}.embed_dim ({part.embed_dim}) must be a multiple of {name}.num_heads")
        if self.decoder.depth < 2 or self.decoder.depth % 2:
            problems.append(f"decoder.depth ({self.decoder.depth}) must be an even number >= 2 (frame/global pairs)")
        if self.encoder.img_size % self.encoder.patch_size:
            problems.append("encoder.img_size must be a multiple of encoder.patch_size")
        if problems:
            raise TeacherError("invalid Pi3 config: " + "; ".join(problems))

    @property
    def depth(self) -> int:
        """Decoder block pairs (frame-wise, then global): what ``--layer`` counts."""
        return self.decoder.depth // 2

    @property
    def patch_size(self) -> int:
        return self.encoder.patch_size

    @property
    def feature_dim(self) -> int:
        """A pair's frame-wise and global tokens side by side, as ``Pi3.decode`` returns the last pair."""
        return 2 * self.decoder.embed_dim

    @property
    def patch_start_idx(self) -> int:
        return self.decoder.num_register_tokens

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def tensor_shapes(self) -> dict[str, tuple[int, ...]]:
        """Every trunk tensor under the released checkpoint's names, with its shape (no torch needed)."""
        enc, dec = self.encoder, self.decoder
        side = enc.img_size // enc.patch_size
        shapes: dict[str, tuple[int, ...]] = {
            "register_token": (1, 1, dec.num_register_tokens, dec.embed_dim),
            "encoder.cls_token": (1, 1, enc.embed_dim),
            "encoder.pos_embed": (1, 1 + side * side, enc.embed_dim),
            "encoder.register_tokens": (1, enc.num_register_tokens, enc.embed_dim),
            "encoder.patch_embed.proj.weight": (enc.embed_dim, 3, enc.patch_size, enc.patch_size),
            "encoder.patch_embed.proj.bias": (enc.embed_dim,),
            "encoder.norm.weight": (enc.embed_dim,),
            "encoder.norm.bias": (enc.embed_dim,),
        }
        for i in range(enc.depth):
            shapes |= block_shapes(f"encoder.blocks.{i}.", enc.embed_dim, enc.mlp_ratio, None)
        head_dim = dec.embed_dim // dec.num_heads if dec.qk_norm else None
        for i in range(dec.depth):
            shapes |= block_shapes(f"decoder.{i}.", dec.embed_dim, dec.mlp_ratio, head_dim)
        return shapes

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Pi3Config:
        """A config as the reference fixture's ``config`` gives it: ``{"encoder": {...}, "decoder": {...}}``."""
        unknown = sorted(set(data) - {"encoder", "decoder"})
        if unknown:
            raise TeacherError(f"unknown Pi3 config field(s): {', '.join(unknown)}")
        parts = {}
        for name, kind in (("encoder", Pi3EncoderConfig), ("decoder", Pi3DecoderConfig)):
            values = data.get(name, {})
            if not isinstance(values, dict):
                raise TeacherError(f"Pi3 config field {name} must be an object")
            extra = sorted(set(values) - {f.name for f in fields(kind)})
            if extra:
                raise TeacherError(f"unknown Pi3 config field(s): {name}.{f', {name}.'.join(extra)}")
            parts[name] = kind(**values)
        return cls(**parts)

    @classmethod
    def from_json(cls, path: str | Path) -> Pi3Config:
        return cls.from_dict(read_config_json(path))


PRESETS: dict[str, Pi3Config] = {
    "pi3": Pi3Config(),  # the released yyfz233/Pi3
    # The reference fixture's shape: for demos and tests with --random-init.
    "pi3-tiny": Pi3Config(Pi3EncoderConfig(embed_dim=64, depth=2, num_heads=4),
                          Pi3DecoderConfig(embed_dim=64, depth=4, num_heads=4)),  # fmt: skip
}

# What the released checkpoint holds beyond the trunk: never needed for features.
HEADS = ("point_decoder.", "point_head.", "conf_decoder.", "conf_head.", "camera_decoder.", "camera_head.",
         "image_mean", "image_std")  # fmt: skip
CHECKPOINT_KEYS = TrunkKeys("Pi3", "decoder.", lambda key: not key.startswith(HEADS), config_name="Pi3")
