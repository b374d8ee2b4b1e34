"""int8 target rows: a fixed per-channel mean removed, a fixed randomized Hadamard rotation, then int8 per token.

Trained ViTs carry a few "massive" channels, nearly constant across inputs (arXiv 2402.17762): per-token absmax int8
of such a row spends its 255 steps on one channel. Removing a per-channel mean takes out their constant part, and
the rotation ``R = H·diag(signs)/√D`` (H the Sylvester Hadamard matrix, signs fixed by a seed) spreads what remains of
any outlier over every channel (QuaRot, arXiv 2404.00456), so each token's values are near-Gaussian and one fp16
scale per token serves them all. ``R`` is orthogonal: squared errors of the rotated codes are the errors of the rows.

A stored row is ``[tokens, D + 2]`` int8: the token's ``D`` codes in -127..127, then its fp16 scale's two bytes
(little-endian). Numpy only, so the store reads it without torch; ``dequantise_torch`` is the same on a GPU.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import Any

import numpy as np

__all__ = [
    "ROTATION_SEED",
    "SCALE_BYTES",
    "UNWRITTEN_CODE",
    "Int8Quantiser",
    "dequantise_torch",
    "hadamard",
    "per_token_dequantise",
    "per_token_int8",
    "rotation_signs",
]

ROTATION_SEED = 0  # the signs of every store's rotation; recorded with each quantiser
SCALE_BYTES = 2  # one float16 per token
UNWRITTEN_CODE = -128  # the fill value: no code takes it (codes are clipped to ±127)
_LEVELS = 127
QUANTISER_FORMAT = "featcache-int8-hadamard-1"
_FLOAT16_MAX = float(np.finfo(np.float16).max)  # rows are served as float16: so is a mean of them


def rotation_signs(seed: int, dim: int) -> np.ndarray:
    """``dim`` signs ±1 from ``seed``: SHA-256 in counter mode, the same on every machine and library version."""
    stream = b"".join(hashlib.sha256(seed.to_bytes(8, "little", signed=True) + block.to_bytes(8, "little")).digest()
                      for block in range(-(-dim // 256)))  # fmt: skip
    bits = np.unpackbits(np.frombuffer(stream, dtype=np.uint8))[:dim]
    return np.where(bits == 1, 1.0, -1.0).astype(np.float32)


@lru_cache(maxsize=8)
def _sylvester(size: int) -> np.ndarray:
    matrix = np.ones((1, 1), dtype=np.float32)
    while matrix.shape[0] < size:
        matrix = np.block([[matrix, matrix], [matrix, -matrix]])
    return matrix


def hadamard(x: np.ndarray) -> np.ndarray:
    """``x @ H`` along the last axis (H the Sylvester Hadamard matrix of that size, a power of two; ``H = Hᵀ``,
    ``H·H = D·I``), float32. ``H_D = H_a ⊗ H_b`` (D = a·b), so a row seen as an ``[a, b]`` matrix X becomes
    ``H_a X H_b``: two small matmuls, 2·D·(a + b) flops a row instead of 2·D²."""
    dim = x.shape[-1]
    if dim < 1 or dim & (dim - 1):
        raise ValueError(f"a Hadamard rotation needs a power-of-two width, not {dim}")
    b = 1 << (dim.bit_length() // 2)
    a = dim // b
    rows = np.asarray(x, dtype=np.float32).reshape(-1, a, b)
    n = len(rows)
    # X·H_b as one GEMM over every row, then (H_a·X)ᵀ = Xᵀ·H_a as another: two calls, not one per row.
    right = (rows.reshape(n * a, b) @ _sylvester(b)).reshape(n, a, b).transpose(0, 2, 1).reshape(n * b, a)
    return (right @ _sylvester(a)).reshape(n, b, a).transpose(0, 2, 1).reshape(x.shape)


def per_token_int8(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric absmax int8 of each row of the last axis: ``(codes int8, scales float16)``, the scale rounded up to
    float16 first so that no code passes ±127."""
    values = np.asarray(values, dtype=np.float32)
    absmax = np.abs(values).max(axis=-1, keepdims=True)
    scales = (absmax / _LEVELS).astype(np.float16)
    too_small = scales.astype(np.float32) * _LEVELS < absmax
    scales[too_small] = np.nextafter(scales[too_small], np.float16(np.inf))
    scaled = values / np.where(scales > 0, scales.astype(np.float32), 1.0)
    np.rint(scaled, out=scaled)
    np.clip(scaled, -_LEVELS, _LEVELS, out=scaled)
    return scaled.astype(np.int8), scales[..., 0]


def per_token_dequantise(codes: np.ndarray, scales: np.ndarray) -> np.ndarray:
    values = codes.astype(np.float32)
    values *= scales.astype(np.float32)[..., None]
    return values


@dataclass(frozen=True)
class Int8Quantiser:
    """What encodes and decodes one camera's rows of an int8 array: the per-channel ``mean`` and the rotation's
    ``seed``, fixed when its first shard is written and named by ``digest`` in every shard record."""

    mean: np.ndarray  # [D] float32
    seed: int
    # ±1 per channel; None: drawn from ``seed`` (``rotation_signs``). Stored in the quantiser file and its digest,
    # so decoding never depends on how a library draws random numbers.
    signs: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.signs is None:
            object.__setattr__(self, "signs", rotation_signs(self.seed, int(self.mean.shape[0])))

    @classmethod
    def fit(cls, rows: np.ndarray, seed: int) -> Int8Quantiser:
        """The quantiser of rows ``[n, tokens, D]``: their mean over frames and tokens, per channel."""
        rows = np.asarray(rows, dtype=np.float32)
        return cls(rows.reshape(-1, rows.shape[-1]).mean(axis=0, dtype=np.float64).astype(np.float32), int(seed))

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    @cached_property
    def digest(self) -> str:
        data = (np.ascontiguousarray(self.mean, dtype="<f4").tobytes() + self.seed.to_bytes(8, "little", signed=True)
                + np.packbits(self.signs > 0).tobytes())
        return f"sha256:{hashlib.sha256(data).hexdigest()}"

    def rotate(self, rows: np.ndarray) -> np.ndarray:
        values = np.array(rows, dtype=np.float32)  # one copy, then in place: H((x − μ) · s / √D)
        values -= self.mean
        values *= self._unsigns
        return hadamard(values)

    def unrotate(self, rotated: np.ndarray) -> np.ndarray:
        out = hadamard(rotated)
        out *= self._unsigns
        out += self.mean
        return out

    @cached_property
    def _unsigns(self) -> np.ndarray:
        return self.signs / np.float32(np.sqrt(self.dim))

    def encode(self, rows: np.ndarray) -> np.ndarray:
        """Rows ``[..., tokens, D]`` (any float) → stored ``[..., tokens, D + 2]`` int8."""
        codes, scales = per_token_int8(self.rotate(rows))
        scale_bytes = np.ascontiguousarray(scales.astype("<f2")).view(np.int8).reshape(*scales.shape, SCALE_BYTES)
        return np.concatenate([codes, scale_bytes], axis=-1)

    def split(self, stored: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Stored rows → ``(codes [..., tokens, D] int8, scales [..., tokens] float16)``."""
        codes = stored[..., : self.dim]
        scales = np.ascontiguousarray(stored[..., self.dim :]).view("<f2")[..., 0]
        return codes, scales

    def decode(self, stored: np.ndarray) -> np.ndarray:
        """Stored rows → the rows, float16 (Inf where damaged codes overflow it: readers and verify refuse those)."""
        codes, scales = self.split(stored)
        with np.errstate(over="ignore"):
            return self.unrotate(per_token_dequantise(codes, scales)).astype(np.float16)

    def to_dict(self) -> dict[str, Any]:
        return {"format": QUANTISER_FORMAT, "seed": self.seed, "mean": self.mean.astype(np.float32).tolist(),
                "signs": np.packbits(self.signs > 0).tobytes().hex(), "digest": self.digest}  # fmt: skip

    @classmethod
    def from_dict(cls, data: Any, where: str, width: int | None = None) -> Int8Quantiser:
        """The quantiser a file holds, checked for sense (a mean of ``width`` finite channels within float16's
        range, its signs and seed) as well as its digest; ``ValueError`` naming ``where`` otherwise."""
        if not isinstance(data, dict):
            raise ValueError(f"{where}: not a quantiser (a JSON {type(data).__name__}, not an object)")
        if data.get("format") != QUANTISER_FORMAT:
            raise ValueError(f"{where}: quantiser format {data.get('format')!r}, this featcache reads "
                             f"{QUANTISER_FORMAT!r}")  # fmt: skip
        mean, seed, signs = data.get("mean"), data.get("seed"), data.get("signs")
        if not isinstance(mean, list) or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in mean):
            raise ValueError(f"{where}: not a quantiser (its mean is not a list of numbers)")
        dim = len(mean)
        if dim < 1 or dim & (dim - 1) or (width is not None and dim != width):
            wanted = f"the rows' width, {width}" if width is not None else "a power of two"
            raise ValueError(f"{where}: not a quantiser (its mean has {dim} channels, not {wanted})")
        values = np.asarray(mean, dtype=np.float64)
        if not (np.isfinite(values).all() and np.abs(values).max() <= _FLOAT16_MAX):
            raise ValueError(f"{where}: not a quantiser (its mean holds values that are not finite float16 values)")
        if not isinstance(seed, int) or isinstance(seed, bool) or not -(2**63) <= seed < 2**63:
            raise ValueError(f"{where}: not a quantiser (its seed {seed!r} is not a 64-bit integer)")
        try:
            packed = bytes.fromhex(signs) if isinstance(signs, str) else None
        except ValueError:
            packed = None
        if packed is None or len(packed) != -(-dim // 8):
            raise ValueError(f"{where}: not a quantiser (its signs are not {-(-dim // 8)} bytes of hex)")
        bits = np.unpackbits(np.frombuffer(packed, dtype=np.uint8))[:dim]
        quantiser = cls(values.astype(np.float32), seed, np.where(bits == 1, 1.0, -1.0).astype(np.float32))
        if quantiser.digest != data.get("digest"):
            raise ValueError(f"{where}: its mean and seed do not match its digest (the file is damaged)")
        return quantiser

    def to_json(self) -> str:
        return json.dumps(self.to_dict())


def dequantise_torch(codes: Any, scales: Any, quantiser: Int8Quantiser) -> Any:
    """``Int8Quantiser.decode`` on torch tensors (codes ``[..., tokens, D]`` int8, scales ``[..., tokens]``), on
    their device, float32: for a trainer that copies the half-size codes to the GPU and dequantises there."""
    import torch

    values = codes.float() * scales.float().unsqueeze(-1)
    dim = values.shape[-1]
    b = 1 << ((dim.bit_length() - 1 + 1) // 2)
    a = dim // b
    left, right = (torch.as_tensor(_sylvester(n), device=values.device) for n in (a, b))
    rotated = (left @ values.reshape(-1, a, b) @ right).reshape(values.shape)
    signs = torch.as_tensor(quantiser.signs, device=values.device) / dim**0.5
    return rotated * signs + torch.as_tensor(quantiser.mean, device=values.device)
