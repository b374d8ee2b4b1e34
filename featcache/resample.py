"""Pillow's resampling (``Image.resize`` with BICUBIC or LANCZOS), reproduced exactly in torch, so frames can cross
to the teacher's device as uint8 and be resized there with the very values the CPU path gives.

Pillow (``libImaging/Resample.c``) resizes in two passes, horizontal then vertical, each rounding to uint8: per
output pixel, a kernel of weights computed in double precision, normalised to sum to 1, then converted to
fixed point with 22 fractional bits; the pass sums ``pixel × weight`` in integers, adds half, shifts and clamps.
Here the same weights are built (in float64 on the CPU, as Pillow builds them), laid out as a dense
``[input, output]`` matrix per axis, and each pass is one matrix product in float64: every product and sum is an
integer below 2**32, so float64 holds it exactly, and the rounding is Pillow's. Tested equal, value for value, to
Pillow on random images, the sample data and photographs, upsampling and downsampling.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np
import torch

__all__ = ["FILTERS", "pillow_resize"]

_PRECISION_BITS = 32 - 8 - 2  # Pillow's fixed point for 8-bit images


def _bicubic(x: np.ndarray) -> np.ndarray:
    a = -0.5
    x = np.abs(x)
    near, far = x < 1.0, (x >= 1.0) & (x < 2.0)
    out = np.zeros_like(x)
    out[near] = ((a + 2.0) * x[near] - (a + 3.0)) * x[near] * x[near] + 1
    out[far] = (((x[far] - 5) * x[far] + 8) * x[far] - 4) * a
    return out


def _sinc(x: np.ndarray) -> np.ndarray:
    out = np.ones_like(x)
    nonzero = x != 0.0
    scaled = x[nonzero] * math.pi
    out[nonzero] = np.sin(scaled) / scaled
    return out


def _lanczos(x: np.ndarray) -> np.ndarray:
    out = np.zeros_like(x)
    inside = (x >= -3.0) & (x < 3.0)
    out[inside] = _sinc(x[inside]) * _sinc(x[inside] / 3)
    return out


# Pillow's filter name → (kernel, support in input pixels at scale 1).
FILTERS: dict[str, tuple[Callable[[np.ndarray], np.ndarray], float]] = {"bicubic": (_bicubic, 2.0),
                                                                       "lanczos": (_lanczos, 3.0)}  # fmt: skip


@functools.cache
def _weights(in_size: int, out_size: int, name: str) -> np.ndarray:
    """``[in_size, out_size]`` float64 of Pillow's fixed-point weights (``precompute_coeffs`` then
    ``normalize_coeffs_8bpc``)."""
    kernel, kernel_support = FILTERS[name]
    scale = in_size / out_size
    filter_scale = max(scale, 1.0)
    support = kernel_support * filter_scale
    matrix = np.zeros((in_size, out_size), dtype=np.float64)
    for out in range(out_size):
        center = (out + 0.5) * scale
        first = max(int(center - support + 0.5), 0)  # C's truncating cast, as Pillow's
        stop = min(int(center + support + 0.5), in_size)
        taps = kernel((np.arange(first, stop, dtype=np.float64) - center + 0.5) * (1.0 / filter_scale))
        total = 0.0
        for tap in taps:  # summed in order, as Pillow sums
            total += tap
        if total != 0.0:
            taps = taps / total
        fixed = taps * (1 << _PRECISION_BITS)
        matrix[first:stop, out] = np.trunc(np.where(taps < 0, fixed - 0.5, fixed + 0.5))
    return matrix


@functools.cache
def _device_weights(in_size: int, out_size: int, name: str, device: torch.device) -> torch.Tensor:
    """``_weights`` on ``device``, copied there once rather than with every batch."""
    return torch.from_numpy(_weights(in_size, out_size, name)).to(device)


def _pass(pixels: torch.Tensor, out_size: int, name: str) -> torch.Tensor:
    """One pass along the last axis of float64 ``pixels``: Pillow's integer sums, rounding and clamping."""
    weights = _device_weights(pixels.shape[-1], out_size, name, pixels.device)
    sums = pixels @ weights + (1 << (_PRECISION_BITS - 1))
    return torch.floor(sums * (1.0 / (1 << _PRECISION_BITS))).clamp_(0, 255)


def pillow_resize(frames: torch.Tensor, size: tuple[int, int], name: str = "bicubic") -> torch.Tensor:
    """``[N, H, W, C]`` uint8 (on any device) → ``[N, C, height, width]`` uint8 for ``size = (width, height)``:
    what ``Image.fromarray(frame).resize(size, BICUBIC | LANCZOS)`` gives for each frame, channels first."""
    if frames.dtype != torch.uint8 or frames.ndim != 4:
        raise ValueError(f"expected [N, H, W, C] uint8 frames, got {frames.dtype} {list(frames.shape)}")
    if name not in FILTERS:
        raise ValueError(f"filter must be one of {', '.join(FILTERS)}, got {name!r}")
    width, height = size
    pixels = frames.permute(0, 3, 1, 2).to(torch.float64)  # [N, C, H, W]
    if pixels.shape[-1] != width:  # Pillow skips a pass whose size does not change, and its rounding with it
        pixels = _pass(pixels, width, name)
    if pixels.shape[-2] != height:
        pixels = _pass(pixels.transpose(-1, -2), height, name).transpose(-1, -2)
    return pixels.to(torch.uint8)
