"""The policy's image, as UniVLA's LIBERO evaluation makes it (``get_libero_image`` and ``get_vla_action``'s centre
crop), without TensorFlow and equal to it: the agentview frame rotated 180°, a JPEG round trip (quality 95, decoded
with libjpeg-turbo's fast integer IDCT as TensorFlow's ``decode_image`` decodes), TensorFlow's antialiased
Lanczos-3 resize to 224 (``tf.image.resize(..., "lanczos3", antialias=True)``: rows then columns, float32, weights as
its ``scale_and_translate`` kernel computes them), rounded half to even and clipped; with ``center_crop``, the
centred box of area 0.9 resized back bilinearly as ``tf.image.crop_and_resize`` does, then saturated to uint8.

Measured on real LIBERO renders against TensorFlow's own output (``tests/reference/libero_eval_images_ref_a``):
0 of 255 differ after the crop; the resize differs by one level on 1 value in 150,000 (a float32 sum landing on
a rounding boundary), none by more.
"""

from __future__ import annotations

import functools
import io
import math

import numpy as np
import simplejpeg
import torch
from PIL import Image

__all__ = ["CENTER_CROP_AREA", "POLICY_IMAGE_SIZE", "crop_center", "jpeg_round_trip", "policy_image", "tf_resize"]

POLICY_IMAGE_SIZE = 224
CENTER_CROP_AREA = 0.9  # UniVLA's crop_scale for policies trained with image augmentation
_LANCZOS_RADIUS = np.float32(3.0)
_PI = np.float32(3.14159265359)  # TensorFlow's constant in its Lanczos kernel


def jpeg_round_trip(frame: np.ndarray, quality: int = 95) -> np.ndarray:
    """``tf.io.decode_image(tf.image.encode_jpeg(frame))``: Pillow's encoder at TensorFlow's default quality gives
    bytes whose decoding equals TensorFlow's, and libjpeg-turbo's fast IDCT decodes them as TensorFlow does."""
    encoded = io.BytesIO()
    Image.fromarray(frame).save(encoded, format="JPEG", quality=quality)
    return simplejpeg.decode_jpeg(encoded.getvalue(), colorspace="RGB", fastdct=True, fastupsample=False)


def _lanczos3(x: np.ndarray) -> np.ndarray:
    x = np.abs(x).astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        value = _LANCZOS_RADIUS * np.sin(_PI * x) * np.sin(_PI * x / _LANCZOS_RADIUS) / (_PI * _PI * x * x)
    return np.where(x > _LANCZOS_RADIUS, np.float32(0), np.where(x <= np.float32(1e-3), np.float32(1), value))


@functools.cache
def _spans(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    """(first input index, ``[out_size, span]`` float32 weights) of each output pixel, as TensorFlow's
    ``ComputeSpansCore`` makes them for an antialiased Lanczos-3 resize without translation."""
    inv_scale = np.float32(1) / (np.float32(out_size) / np.float32(in_size))
    kernel_scale = max(inv_scale, np.float32(1))
    reach = np.float32(_LANCZOS_RADIUS * kernel_scale)
    span = min(2 * math.ceil(reach) + 1, in_size)
    starts, weights = np.zeros(out_size, np.int64), np.zeros((out_size, span), np.float32)
    for x in range(out_size):
        sample = np.float32(np.float32(x + 0.5) * inv_scale)
        if sample < 0 or sample > in_size:
            continue
        first = min(max(math.ceil(np.float32(sample - reach - np.float32(0.5))), 0), in_size - 1)
        stop = min(max(math.floor(np.float32(sample + reach - np.float32(0.5))), 0), in_size - 1) + 1
        positions = (np.arange(first, stop, dtype=np.float32) + np.float32(0.5) - sample).astype(np.float32)
        taps = _lanczos3(np.abs(positions * (np.float32(1) / kernel_scale)))
        total = np.float32(0)
        for tap in taps:  # in order, in float32, as TensorFlow sums them
            total = np.float32(total + tap)
        starts[x] = first
        if abs(total) >= 1000 * np.finfo(np.float32).tiny:
            weights[x, : len(taps)] = taps * (np.float32(1) / total)
    return starts, weights


def _resize_axis(pixels: torch.Tensor, out_size: int) -> torch.Tensor:
    """Resample the first axis of float32 ``pixels``, adding each tap's product in turn as TensorFlow does."""
    in_size = pixels.shape[0]
    starts, weights = (torch.from_numpy(a) for a in _spans(in_size, out_size))
    shape = (-1, *([1] * (pixels.ndim - 1)))
    out = torch.zeros((out_size, *pixels.shape[1:]), dtype=torch.float32)
    for tap in range(weights.shape[1]):
        source = starts + tap
        weight = torch.where(source < in_size, weights[:, tap], 0.0)
        out = out + pixels[source.clamp(max=in_size - 1)] * weight.view(shape)
    return out


def tf_resize(frame: np.ndarray, size: int = POLICY_IMAGE_SIZE) -> np.ndarray:
    """``[H, W, 3]`` uint8 → ``[size, size, 3]`` uint8: TensorFlow's antialiased Lanczos-3 resize, rounded half to
    even and clipped, as UniVLA's evaluation converts it."""
    pixels = torch.from_numpy(np.ascontiguousarray(frame)).to(torch.float32)
    resized = _resize_axis(_resize_axis(pixels, size).transpose(0, 1), size).transpose(0, 1)
    return resized.round().clamp(0, 255).to(torch.uint8).numpy()


def crop_center(image: np.ndarray, area: float = CENTER_CROP_AREA) -> np.ndarray:
    """``[H, W, 3]`` uint8 → the same size: the centred box of ``area`` (side √area of each dimension), resized back
    bilinearly as ``tf.image.crop_and_resize``, clipped to [0, 1], then to uint8 by ``convert_image_dtype``."""
    height, width = image.shape[:2]
    pixels = image.astype(np.float32) * np.float32(1 / 255)
    side = np.float32(min(max(np.sqrt(np.float32(area)), 0), 1))
    low = np.float32((np.float32(1) - side) / np.float32(2))
    high = np.float32(low + side)

    def lerp_positions(size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        step = np.float32(np.float32((high - low) * np.float32(size - 1)) / np.float32(size - 1))
        where = (np.float32(low * np.float32(size - 1)) + np.arange(size, dtype=np.float32) * step).astype(np.float32)
        below = np.floor(where).astype(np.int64)
        return below, np.ceil(where).astype(np.int64), (where - below).astype(np.float32)

    top, bottom, y_lerp = lerp_positions(height)
    left, right, x_lerp = lerp_positions(width)
    x_lerp = x_lerp[None, :, None]
    upper = pixels[top][:, left] + (pixels[top][:, right] - pixels[top][:, left]) * x_lerp
    lower = pixels[bottom][:, left] + (pixels[bottom][:, right] - pixels[bottom][:, left]) * x_lerp
    cropped = np.clip(upper + (lower - upper) * y_lerp[:, None, None], 0, 1).astype(np.float32)
    return np.clip(cropped * np.float32(255.5), 0, 255).astype(np.uint8)


def policy_image(frame_uint8: np.ndarray, center_crop: bool = False) -> np.ndarray:
    """LIBERO's ``agentview_image`` (``[H, W, 3]`` uint8) → the ``[224, 224, 3]`` uint8 image UniVLA's policy sees."""
    frame = np.asarray(frame_uint8)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"expected an [H, W, 3] uint8 frame, got {frame.dtype} {list(frame.shape)}")
    image = tf_resize(jpeg_round_trip(np.ascontiguousarray(frame[::-1, ::-1])))
    return crop_center(image) if center_crop else image
